"""pip's build step for the compiled kernels (``kalman_baseline/_kernels.c``): one C compiler call
at install (~1 s), so that the first run of a fresh install is as fast as any later one.

``pip install -e .`` builds the library into the source tree (where the editable install
imports from); a wheel gets it as a platform file. No compiler, or a compiler error: the install
still succeeds with a warning, and the thesis filters run on the numpy reference (the same
results, slower) until a compiler is there (kalman_baseline.kernels then builds at first use).
"""

from __future__ import annotations

import importlib.util
import tempfile
from pathlib import Path

from hatchling.builders.hooks.plugin.interface import BuildHookInterface


def _build_module(root: Path):
    # by path: the package's __init__ (and numpy) are not importable in pip's build environment
    spec = importlib.util.spec_from_file_location("kalman_baseline_build", root / "kalman_baseline" / "_build.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class KernelsBuildHook(BuildHookInterface):
    PLUGIN_NAME = "custom"

    def initialize(self, version: str, build_data: dict) -> None:
        if self.target_name != "wheel":
            return
        root = Path(self.root)
        b = _build_module(root)
        out = root / "kalman_baseline" if version == "editable" else Path(tempfile.mkdtemp())
        try:
            lib = b.build(out, shared=False)  # the package's folder, or a fresh temporary one
        except b.BuildError as exc:
            self.app.display_warning(f"fgfusion: the compiled kernels were not built ({exc}); the thesis "
                                     "filters will run on the numpy reference")
            return
        self.app.display_info(f"fgfusion: built the compiled kernels {lib.name}")
        build_data["pure_python"] = False
        build_data["infer_tag"] = True
        if version != "editable":
            build_data["force_include"][str(lib)] = f"kalman_baseline/{lib.name}"
