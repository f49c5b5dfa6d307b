"""Model families that ship with avo-xai, one module each (monodepth2, SC-SfMLearner, ...).

Importing this package imports every module in it, and each module registers its family at its
end (``FAMILY = file_family(...)`` for a family named by a file or folder, else
``register_family(ModelFamily(...))``), so a new family is one new file here: no
list to extend. Modules whose names start with ``_`` are helpers and are not imported.
"""

from __future__ import annotations

import importlib
import pkgutil

for _module in pkgutil.iter_modules(__path__):
    if not _module.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_module.name}")
