"""The prepare job: a dataset's source index (``sources``), one sample built from its raw files
(``sample_builder``, ``source_images``, with the array functions of ``pipeline.stages``), the Dask
job that plans shards, submits tasks, resumes from commit markers and writes the manifest last
(``job``), and the hashes that decide what a rerun keeps (``stage_hashes``).

May import: the model stages, the array stages, storage, settings and ``viewbridge``; never the
stream or a command.
"""
