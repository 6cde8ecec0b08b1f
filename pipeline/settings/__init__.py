"""Settings, the lowest layer: configs and their schema (``config``, ``config_schema``), the dataset
descriptions (``datasets``), where shipped files are (``resources``), logging and verbosity
(``console``) and the process's allocator setting (``allocator``).

May import: ``viewbridge`` only (its errors); every other package may import this one.
"""
