"""vitadrake: ViTa-Zero visuotactile 6D object pose estimation as a Drake Diagram."""

__version__ = "0.1.0"
