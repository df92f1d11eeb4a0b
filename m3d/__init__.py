"""m3d: text to textured 3D meshes with the Magic3D method, as composable command-line tools.

Importing the package is cheap: heavy dependencies (torch, safetensors, ...) are imported by the
modules that use them, and the command line imports those inside command bodies.

Importing it also asks PyTorch (unless the environment already says otherwise) to back CPU
tensors of 2 MiB and more with transparent huge pages (`THP_MEM_ALLOC_ENABLE`, read at the
first large allocation): a fresh gradient of the paper's 128 MiB hash table then costs 64 page
faults instead of 32768, which made the hash encoding's forward+backward step about 1.5× faster
(docs/performance.md). `THP_MEM_ALLOC_ENABLE=0` turns it off.
"""

import os

__version__ = "0.1.0"

os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
