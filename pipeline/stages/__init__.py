"""Transformations, arrays in and arrays out: no files, no Dask. Panorama alignment, satellite crops
and mosaics, CVFM correspondence fields, feature quantisation and height maps; used by the prepare
job, the model stages and the stream.

May import: settings and ``viewbridge``.
"""
