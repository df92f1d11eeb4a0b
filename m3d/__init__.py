"""m3d: text to textured 3D meshes with the Magic3D method, as composable command-line tools.

Importing the package is cheap: heavy dependencies (torch, safetensors, ...) are imported by the
modules that use them, and the command line imports those inside command bodies.
"""

__version__ = "0.1.0"
