"""Pictures a person looks at: a sample drawn with its compass marks, camera and correspondences
(``sample_drawing``) and the report's inline SVG plots (``svg_plots``).

May import: storage, settings and ``viewbridge``; used by the commands.
"""
