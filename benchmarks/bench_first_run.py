"""The README's main job (``fgfusion bench``) on a fresh clone: first, second and warm runs, and the
same command with ``--methods vqf`` as the floor (imports, loading, one cheap method).

    python benchmarks/bench_first_run.py                 # clone this repository, install, time
    python benchmarks/bench_first_run.py --no-install    # PYTHONPATH only: the first run builds
    python benchmarks/bench_first_run.py --warm 5 --args "--dataset sim:thesis:seed=1"

A fresh clone (``git clone`` of this repository's HEAD into a temporary directory: no
``__pycache__``, no compiled kernels), then, by default, what the README says —
``pip install -e`` — into a fresh virtual environment that sees this interpreter's installed
dependencies (a ``.pth`` line; nothing is downloaded but the build backend), so the timings are
the project's own first-run costs and not a dependency download. With ``--no-install`` the
clone runs from ``PYTHONPATH`` and its first run builds the kernels itself.

The runs see this process's environment but for ``PYTHONDONTWRITEBYTECODE`` (:func:`child_env`):
a host that sets it (this project's shared machine does) would have every run compile the
package's source again, ~1.1 G instructions of a warm run's 7.3 G (15 %, callgrind), so no run
would be warm in the way a user's second run is.

Timed (wall and the child's CPU seconds): the install, run 1 (cold: bytecode, kernels, every
cache empty), run 2, then ``--warm`` runs (median), then ``--warm`` runs of ``--methods vqf``
(median). Printed: each, and the ratios the issue asks for (first / warm, second / warm,
warm / vqf). The rows of run 1 and the last warm run are compared: they must be identical.
Nothing here is a test: no thresholds fail. Run it alone (``cpu --alone``) for figures.
"""

from __future__ import annotations

import argparse
import os
import resource
import shlex
import site
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fgfusion import datapath

REPO = Path(__file__).resolve().parents[1]


def _timed(cmd: list[str], env: dict, cwd: Path) -> tuple[float, float, str]:
    """(wall s, CPU s of the child and its children, stdout)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        sys.exit(f"failed ({proc.returncode}): {shlex.join(cmd)}\n{proc.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.stdout


def child_env(environ: dict[str, str], data_root: str) -> dict[str, str]:
    """The runs' environment: ``environ`` with the data root set (when it is not), without
    ``PYTHONPATH`` (the clone's install is what runs) and without ``PYTHONDONTWRITEBYTECODE``
    (the first run writes the clone's bytecode, as a user's does, and the later runs read it)."""
    env = dict(environ)
    env.setdefault(datapath.ENV_ROOT, data_root)  # this checkout's data, for --args
    env.pop("PYTHONPATH", None)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _table(stdout: str) -> list[str]:
    """The rows of the bench table without the timing columns (runtime differs run to run)."""
    lines = [ln for ln in stdout.splitlines() if ln.startswith("sim:") or ln.startswith("broad:")]
    return [" ".join(ln.split()[:-3]) for ln in lines]  # minus setup s, time s, samples/s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repo", default=str(REPO), help="repository to clone (default: this one)")
    ap.add_argument("--no-install", action="store_true", help="run the clone from PYTHONPATH, no pip install")
    ap.add_argument("--warm", type=int, default=3, help="warm runs (median)")
    ap.add_argument("--args", default="", help="extra arguments of fgfusion bench (quoted)")
    args = ap.parse_args()
    extra = shlex.split(args.args)
    with tempfile.TemporaryDirectory(prefix="fgfusion-first-run-") as tmp:
        tmp = Path(tmp)
        clone = tmp / "repo"
        subprocess.run(["git", "clone", "-q", args.repo, str(clone)], check=True)
        env = child_env(dict(os.environ), str(datapath.data_root()))
        if args.no_install:
            python = sys.executable
            env["PYTHONPATH"] = str(clone)
            print("clone on PYTHONPATH (no install): its first run builds the kernels")
        else:
            venv = tmp / "venv"
            subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
            python = str(venv / "bin" / "python")
            site_dir = subprocess.run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                      capture_output=True, text=True, check=True).stdout.strip()
            # this interpreter's dependencies, after the fresh venv's own (where the clone's editable
            # install goes, so the clone wins over any other install of the package)
            Path(site_dir, "zz_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
            w, c, _ = _timed([python, "-m", "pip", "install", "-q", "--no-deps", "-e", str(clone)], env, tmp)
            print(f"pip install -e (fresh venv, dependencies present): {w:6.2f} s wall {c:6.2f} s CPU")
        bench = [python, "-c", "from fgfusion.cli import main; main()", "bench", *extra]
        runs = {}
        for label in ("first", "second"):
            runs[label] = _timed(bench, env, clone)
            print(f"{label:8s} run: {runs[label][0]:6.2f} s wall {runs[label][1]:6.2f} s CPU", flush=True)
        warm = [_timed(bench, env, clone) for _ in range(args.warm)]
        for i, (w, c, _) in enumerate(warm):
            print(f"warm run {i + 1}: {w:6.2f} s wall {c:6.2f} s CPU", flush=True)
        vqf = [_timed([*bench, "--methods", "vqf"], env, clone) for _ in range(args.warm)]
        for i, (w, c, _) in enumerate(vqf):
            print(f"--methods vqf {i + 1}: {w:6.2f} s wall {c:6.2f} s CPU", flush=True)
        med = {k: (statistics.median(r[0] for r in rs), statistics.median(r[1] for r in rs))
               for k, rs in (("warm", warm), ("vqf", vqf))}
        print("\nratios (wall; CPU in brackets):")
        for label in ("first", "second"):
            print(f"  {label} / warm  = {runs[label][0] / med['warm'][0]:5.2f}  "
                  f"({runs[label][1] / med['warm'][1]:5.2f})")
        print(f"  warm / vqf    = {med['warm'][0] / med['vqf'][0]:5.2f}  ({med['warm'][1] / med['vqf'][1]:5.2f})"
              f"   [warm {med['warm'][0]:.2f} s, vqf {med['vqf'][0]:.2f} s wall, medians]")
        same = _table(runs["first"][2]) == _table(warm[-1][2])
        print(f"rows of the first and a warm run identical: {same}")
        print("\n" + warm[-1][2])


if __name__ == "__main__":
    main()
