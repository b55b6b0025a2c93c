"""Built-in plugins. Each line registers one implementation under its name.

Implementations are imported lazily (``lazy``) so listing plugins does not import
torch, diffusers or embreex.
"""

from __future__ import annotations

from . import lazy, register

# --- unwrappers ------------------------------------------------------------
register("unwrapper", "xatlas", lazy("castex.unwrap", "xatlas_unwrap"),
         description="xatlas chart packing (pip xatlas)")
