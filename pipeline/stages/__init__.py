"""Transformations, arrays in and arrays out: no files, no Dask."""
