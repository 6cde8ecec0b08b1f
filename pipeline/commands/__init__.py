"""The commands a user runs, one library module each (``pipeline/cli.py`` only parses and calls them):
training, predict-matches, evaluate-matches, report, inspect, verify, publish, the dry run
(preflight), audit-labels, prepare's summary and the demo.

May import: the prepare job, the stream, the model stages, pictures, storage and settings, and
``viewbridge``. A command never imports another command: what two share lives in a library below.
"""
