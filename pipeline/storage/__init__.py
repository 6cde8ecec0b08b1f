"""Storage and formats: bytes on disk and over the network. Shard tars and their members
(``shards``, ``members``), the manifest and the dataset handle every reader opens (``manifest``,
``dataset``), commit markers (``commits``), Parquet column types (``tables``), the records passed
between the job's parts (``records``), depth encodings (``depth``), predicted-match files
(``match_files``), remote reads with bounds and checksums (``remote``), atomic writes (``atomic``),
the output-folder guard (``output_guard``) and provenance (``provenance``).

May import: settings and ``viewbridge``; nothing that prepares, streams or trains.
"""
