"""labelfactory: an offline pseudo-label factory for open-world 3D object detection.

The package holds the machinery (geometry, data adapters, artifact store, runtime, models,
evaluation, visualisation); ``labelfactory.stages`` holds one module per pipeline stage and
``labelfactory.schemas`` the Arrow schemas of every artifact.
"""

__version__ = "0.1.0"
