"""Runs of (sequence × method spec) as tasks: in this process, or on a Dask cluster.

The engine behind ``fgfusion bench --workers N`` / ``--scheduler ADDRESS`` and ``fgfusion tune``.

* A task names its work, never carries it: the dataset spec, the sequence's index and name in
  it, the method (with its registry target, so a plug-in registered in the client resolves on a
  worker that can import its module) and one or more parameter sets. The worker loads the
  sequences itself (cached per worker process), so the data must be at the same path on every
  machine; nothing but names and rows crosses the network.
* Each run is :func:`fgfusion.bench.run_bench` on one sequence, the code of the serial bench,
  so the rows are the serial rows (same numbers to the last digit; only the timings differ).
* A method that raises gives an error row (as in the serial bench); a task whose worker dies
  (killed, out of memory, a crash in compiled code) gives error rows for its runs, after Dask
  retried it once on another worker; the other tasks go on.
* With a :class:`~fgfusion.store.ResultStore` every finished task's rows are appended as they
  arrive, and ``resume`` skips runs whose rows are already there (without error).

Dask (``dask.distributed``) is imported only when a cluster is used: ``pip install
'fgfusion[parallel]'``.

Nothing listens beyond this machine unless asked: a local cluster (``workers=N``) binds its
scheduler, workers and dashboard to 127.0.0.1. A cluster across machines should use Dask's TLS
(``tls://`` addresses, certificates signed by the cluster's own CA, checked both ways): give the
scheduler's ``tls://`` address and a security file (:func:`load_security`); a plain ``tcp://``
scheduler that is not on a loopback address is unencrypted and unauthenticated (whoever reaches
its port can run code on the workers), and :class:`Engine` logs a warning for it.
"""

from __future__ import annotations

import functools
import logging
import math
import platform
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from . import __version__, bench, estimators
from .fingerprints import ContentCache, code_digest, code_identity, file_stamps, sequence_digest
from .network import is_loopback as is_loopback_address
from .registry import Entry
from .store import ResultStore, row_key, run_identity

log = logging.getLogger(__name__)

__all__ = ["Task", "Engine", "run_runs", "bench_parallel", "load_security", "is_loopback_address"]


@dataclass(frozen=True)
class Task:
    dataset: str
    index: int  # of the sequence among the spec's sequences
    sequence: str
    method: str
    target: str  # registry target "module:function"
    params: tuple  # of dicts: one run each
    calibration: str | None = None
    slam: str | None = None
    euler: bool = True
    code: str | None = None  # the client's code digest: checked where the task runs

    @property
    def label(self) -> str:
        return f"{self.method} on {self.sequence}"


# ----------------------------------------------------------------------------------------------
# what runs on a worker (module-level functions: Dask pickles them by reference)

def _named_files(dataset: str, slam) -> list[Path]:
    """The files and folders a spec names: its path, every option value naming one (``mag_calib=FILE``,
    ``truth=GT.txt``: as given, or beside the spec's path as slamfile resolves it), and the SLAM
    option's files."""
    from .datasets import parse_spec

    try:
        _, path, opts = parse_spec(dataset)
    except ValueError:  # the load reports it
        return []
    names = [path] + [str(v) for v in opts.values() if isinstance(v, str)]
    names += [str(x) for x in (slam if isinstance(slam, (tuple, list)) else [slam]) if x]
    out = []
    for name in names:
        for p in (Path(name), Path(path).parent / name):
            try:
                if p.exists():
                    out.append(p)
                    break
            except OSError:
                continue
    return out


def _stamp(dataset: str, slam) -> tuple:
    """The :func:`~fgfusion.fingerprints.file_stamps` of every file a spec names
    (:func:`_named_files`; a folder: its files): a cached load is reused only while they are
    unchanged (a long-lived process whose data, truth or calibration file was edited loads it
    again)."""
    return tuple(s for p in _named_files(dataset, slam) for s in file_stamps(p))


def _loaded(dataset: str, slam) -> tuple[list, list[str]]:
    """The spec's sequences as loaded here and their content digests (both cached per process)."""
    return _loaded_at(dataset, slam, _stamp(dataset, slam))


@functools.lru_cache(maxsize=2)
def _loaded_at(dataset: str, slam, stamp):
    # slam: a trajectory file, or (file, pose kind, camera calibration) as the CLI's --slam,
    # --slam-pose, --camera-calib (a tuple: hashable for the cache, JSON-able for the store key)
    if isinstance(slam, (tuple, list)):
        file, pose, calib = slam
        seqs = bench.load_sequences([dataset], slam_file=file, slam_pose=pose, camera_calib=calib)
    else:
        seqs = bench.load_sequences([dataset], slam_file=slam)
    return seqs, [sequence_digest(s) for s in seqs]


def list_sequences(dataset: str, slam: str | None = None) -> list[tuple[str, list[str], str]]:
    """(name, groups, content digest) of every sequence of a spec, loaded where this runs."""
    seqs, digests = _loaded(dataset, slam)
    return [(s.name, list(s.meta.get("groups", [])), d) for s, d in zip(seqs, digests)]


def worker_code() -> str:
    """The code digest (fgfusion.store.code_digest) where this runs."""
    return code_digest()


# this worker process's memo, shared by the tasks it runs (the SLAM preparation of one sequence's
# slam and fuse-* tasks): content-keyed, so a task never gets what another's data would give
_WORKER_CACHE = ContentCache(size=4)


def execute(task: Task) -> tuple[list[dict], str]:
    """The rows of one task (one per parameter set), computed by the serial bench's code, and the
    content digest of the sequence they were computed from (the data as read where this runs).
    A task made by a client running other code fails here: its rows would be filed under the
    client's code."""
    here = code_digest()
    if task.code is not None and here != task.code:
        raise RuntimeError(f"this worker runs other fgfusion code or dependencies (code digest {here}, the "
                           f"client's {task.code}): install the same version on every machine")
    seqs, digests = _loaded(task.dataset, task.slam)
    seq = seqs[task.index]
    if seq.name != task.sequence:
        raise RuntimeError(f"{task.dataset}: sequence {task.index} is {seq.name!r} here, "
                           f"{task.sequence!r} where the task was made (different data on this machine?)")
    if task.method not in estimators.METHODS:
        estimators.register(Entry(task.method, task.target, "registered by the client"))
    runs = [(task.method, dict(p)) for p in task.params]
    result = bench.run_bench([seq], runs, calibration=task.calibration, progress=False, euler=task.euler,
                             cache=_WORKER_CACHE)
    return result.rows, digests[task.index]


def error_row(task: Task, params: dict, groups: list[str], message: str) -> dict:
    """The row of a run that produced nothing (its worker died): the serial bench's error row."""
    row = {"sequence": task.sequence, "method": task.method, "params": dict(params), "groups": list(groups),
           "dataset": task.dataset}
    row.update({k: None for k in bench.METRIC_KEYS})
    row.update(runtime_s=None, samples=0, samples_per_s=None, error=message)
    return row


# ----------------------------------------------------------------------------------------------
# the scheduler's address and its security

# the client's keys of Dask's own configuration (distributed.yaml) -> distributed.Security's
_TLS_CLIENT_KEYS = {"cert": "tls_client_cert", "key": "tls_client_key"}


def load_security(path):
    """A :class:`distributed.Security` for a client from a security file in Dask's own
    configuration format (YAML or JSON), the section ``distributed.comm.tls`` — so that one
    file can also configure ``dask scheduler``/``dask worker`` (``DASK_CONFIG=FILE``)::

        distributed:
          comm:
            require-encryption: true
            tls:
              ca-file: ca.pem                               # the cluster's CA certificate
              client: {cert: client.pem, key: client-key.pem}   # this client's, signed by it
              scheduler: {cert: ..., key: ...}              # (read by dask scheduler, not here)
              worker: {cert: ..., key: ...}                 # (read by dask worker, not here)

    Relative paths are taken from the file's folder. ``key`` may be left out when the key is
    appended to the certificate file (as in Dask). Encryption is always required."""
    from pathlib import Path

    import yaml
    from distributed import Security

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"security file {path}: not found")
    try:
        conf = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ValueError(f"security file {path}: not YAML/JSON ({exc})") from None
    tls = conf
    for part in ("distributed", "comm", "tls"):
        if not isinstance(tls, dict) or part not in tls:
            raise ValueError(f"security file {path}: no distributed.comm.tls section (expected Dask's "
                             f"configuration format: distributed: comm: tls: ca-file, client: cert, key)")
        tls = tls[part]
    if not isinstance(tls, dict):
        raise ValueError(f"security file {path}: distributed.comm.tls must be a mapping")
    client = tls.get("client") or {}
    if not isinstance(client, dict):
        raise ValueError(f"security file {path}: distributed.comm.tls.client must be a mapping (cert, key)")
    kwargs: dict = {}
    for field_name, value, arg in ([("ca-file", tls.get("ca-file"), "tls_ca_file")]
                                   + [(f"client.{k}", client.get(k), a) for k, a in _TLS_CLIENT_KEYS.items()]):
        if value is None:
            if field_name == "client.key":
                continue  # appended to the certificate file
            raise ValueError(f"security file {path}: distributed.comm.tls.{field_name} missing (a PEM file)")
        file = Path(str(value)).expanduser()
        file = file if file.is_absolute() else path.parent / file
        if not file.is_file():
            raise ValueError(f"security file {path}: distributed.comm.tls.{field_name}: {file} not found")
        kwargs[arg] = str(file)
    if tls.get("ciphers"):
        kwargs["tls_ciphers"] = str(tls["ciphers"])
    return Security(require_encryption=True, **kwargs)


# ----------------------------------------------------------------------------------------------
# the engine


class Engine:
    """``Engine()`` runs in this process; ``Engine(workers=N)`` starts a local cluster of N
    single-threaded worker processes (on 127.0.0.1); ``Engine(scheduler="tcp://host:8786")``
    connects to a running one, ``Engine(scheduler="tls://host:8786", security=FILE)`` over TLS
    (``security``: a file for :func:`load_security` or a :class:`distributed.Security`; without
    it a ``tls://`` address uses the TLS settings of the user's Dask configuration). Use as a
    context manager."""

    def __init__(self, workers: int | None = None, scheduler: str | None = None, *,
                 security=None, allowed_failures: int = 1):
        if workers is not None and scheduler is not None:
            raise ValueError("workers and scheduler: give one (a scheduler has its own workers)")
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise ValueError(f"workers: expected a positive integer, got {workers!r}")
        if security is not None and scheduler is None:
            raise ValueError("security: only with a scheduler (a local cluster listens on 127.0.0.1 only)")
        if scheduler is not None:
            tls = scheduler.startswith("tls://")
            if security is not None and not tls:
                raise ValueError(f"scheduler {scheduler}: a security file needs a tls:// address "
                                 f"(the scheduler started with --protocol tls)")
            if not tls and not is_loopback_address(scheduler):
                log.warning("scheduler %s: plain TCP beyond this machine is unencrypted and "
                            "unauthenticated (whoever reaches the port can run code on the workers); "
                            "use a tls:// address and --security FILE (docs/cli.md)", scheduler)
        self.workers, self.scheduler, self.allowed_failures = workers, scheduler, allowed_failures
        self.security = security
        self.client = None
        self._cluster = None

    @property
    def distributed(self) -> bool:
        return self.workers is not None or self.scheduler is not None

    def describe(self) -> dict:
        if self.scheduler:
            return {"engine": "dask", "scheduler": self.scheduler, "tls": self.scheduler.startswith("tls://")}
        if self.workers:
            return {"engine": "dask", "workers": self.workers}
        return {"engine": "in-process"}

    def __enter__(self) -> Engine:
        if not self.distributed:
            return self
        try:
            import dask
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise RuntimeError("--workers/--scheduler need Dask: pip install 'fgfusion[parallel]'") from None
        # Dask logs every worker start and stop at INFO: keep the CLI's output the table
        if not logging.getLogger().isEnabledFor(logging.DEBUG):
            logging.getLogger("distributed").setLevel(logging.WARNING)
        if self.scheduler:
            sec = self.security
            if sec is not None and not hasattr(sec, "get_connection_args"):
                sec = load_security(sec)
            if self.scheduler.startswith("tls://") and sec is None:
                from distributed import Security

                sec = Security()  # the user's Dask configuration (distributed.comm.tls)
                if not sec.tls_ca_file:
                    raise ValueError(f"scheduler {self.scheduler}: TLS needs certificates: --security FILE "
                                     f"(or distributed.comm.tls in your Dask configuration); docs/cli.md")
            self.client = Client(self.scheduler, security=sec)
        else:
            # a crashed task is retried once on another worker (a worker killed by the machine),
            # then reported. The scheduler of a local cluster runs here, so its config is ours.
            with dask.config.set({"distributed.scheduler.allowed-failures": self.allowed_failures}):
                # this machine only (scheduler, workers, dashboard): Dask's dashboard default listens on
                # every interface; any free port: never a clash
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address="127.0.0.1:0")
                self.client = Client(self._cluster)
        return self

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()
        self.client = self._cluster = None

    @property
    def n_workers(self) -> int:
        if self.client is None:
            return 1
        return max(1, sum(self.client.nthreads().values()))

    def list_sequences(self, dataset: str, slam: str | None) -> list[tuple[str, list[str], str]]:
        if self.client is None:
            return list_sequences(dataset, slam)
        # the rows' keys name the client's code: a worker running other code would compute rows
        # that the store files under the wrong code. Every worker is asked now (a clear stop
        # before any work); each task checks again where it runs (a worker joining later)
        here = code_digest()
        other = {w: d for w, d in self.client.run(worker_code).items() if d != here}
        if other:
            raise RuntimeError(f"{len(other)} of the cluster's workers run other fgfusion code or dependencies "
                               f"({', '.join(f'{w}: {d}' for w, d in sorted(other.items()))}; here {here}): "
                               f"install the same version on every machine")
        return self.client.submit(list_sequences, dataset, slam, pure=False).result()

    def run(self, tasks: list[Task], on_done) -> None:
        """Run ``tasks``; ``on_done(i, result, exc)`` for each as it finishes (any order): ``result``
        from :func:`execute` (rows, data digest), or ``exc`` when the task produced nothing."""
        if self.client is None:
            for i, t in enumerate(tasks):
                on_done(i, execute(t), None)
            return
        from dask.distributed import as_completed

        # as many tasks in flight as the cluster has threads, the next submitted when one is done:
        # every task then starts on an idle worker, so a dying worker takes down only the task it
        # was running (tasks queued behind it on that worker would be killed with it), and rows
        # reach the store in the order of the work (tasks last ~seconds: the round trip is noise)
        pending = iter(range(len(tasks)))
        index: dict = {}

        def submit(i: int):
            fut = self.client.submit(execute, tasks[i], pure=False)
            index[fut.key] = i
            return fut

        ac = as_completed([submit(i) for _, i in zip(range(self.n_workers), pending)])
        for fut in ac:
            i = index.pop(fut.key)
            try:
                rows = fut.result()
            except Exception as exc:  # noqa: BLE001 - a dead worker (KilledWorker) or a loading error
                on_done(i, None, exc)
            else:
                on_done(i, rows, None)
            fut.release()
            nxt = next(pending, None)
            if nxt is not None:
                ac.add(submit(nxt))


# ----------------------------------------------------------------------------------------------
# runs -> tasks -> rows

@dataclass
class RunResult:
    rows: list[dict]
    meta: dict
    sequences: list[tuple[str, str, list[str]]] = field(default_factory=list)  # (spec, name, groups)


def run_runs(specs: list[str], runs: list[tuple[str, dict]], *, engine: Engine,
             calibration: str | None = None, slam: str | None = None, store: ResultStore | None = None,
             resume: bool = False, chunk: int | None = 1, euler: bool = True, progress: bool | None = None,
             fail_fast: bool = False) -> RunResult:
    """Every run (method, params) on every sequence of ``specs``; rows in the serial bench's order
    (sequence-major, then ``runs``). ``chunk`` runs of one method on one sequence make a task
    (None: :func:`default_chunk`)."""
    from tqdm import tqdm

    if resume and store is None:
        raise ValueError("resume needs a results store (--store FILE)")
    sequences: list[tuple[str, int, str, list[str]]] = []
    digests: list[str] = []
    for spec in specs:
        for i, (name, groups, digest) in enumerate(engine.list_sequences(spec, slam)):
            sequences.append((spec, i, name, groups))
            digests.append(digest)
    if chunk is None:
        chunk = default_chunk(len(runs), len(sequences), engine.n_workers)
    # what every row's numbers depend on (fgfusion.store.run_identity), and its key
    per_run = [run_identity(None, None, None, m, p, calibration=calibration, slam=slam, euler=euler)
               for m, p in runs]  # resolved once per run, then per sequence
    idents = [[{**r, "dataset": spec, "sequence": name, "data_sha256": digest} for r in per_run]
              for (spec, _, name, _), digest in zip(sequences, digests)]
    keys = [[row_key(ident) for ident in per_seq] for per_seq in idents]
    rows: list[list[dict | None]] = [[None] * len(runs) for _ in sequences]
    resumed = 0
    tasks: list[Task] = []
    slots: list[list[tuple[int, int]]] = []  # task -> its (sequence, run) cells
    for si, (spec, idx, name, _) in enumerate(sequences):
        todo: list[int] = []
        for ri in range(len(runs)):
            if resume and store.done(keys[si][ri]):
                rows[si][ri] = store.rows[keys[si][ri]]
                resumed += 1
            else:
                todo.append(ri)
        # consecutive runs of one method share a task, up to `chunk` of them
        groups_of_runs: list[list[int]] = []
        for ri in todo:
            if groups_of_runs and len(groups_of_runs[-1]) < chunk and runs[groups_of_runs[-1][-1]][0] == runs[ri][0]:
                groups_of_runs[-1].append(ri)
            else:
                groups_of_runs.append([ri])
        for g in groups_of_runs:
            method = runs[g[0]][0]
            if method not in estimators.METHODS:
                raise ValueError(f"unknown method {method!r}")
            tasks.append(Task(spec, idx, name, method, estimators.METHODS[method].target,
                              tuple(dict(runs[ri][1]) for ri in g), calibration, slam, euler, code_digest()))
            slots.append([(si, ri) for ri in g])

    n_runs = sum(len(s) for s in slots)
    bar = tqdm(total=n_runs, disable=None if progress is None else not progress, unit="run", leave=False)
    failed: list[str] = []

    def on_done(i: int, result: tuple[list[dict], str] | None, exc: BaseException | None) -> None:
        task, cells = tasks[i], slots[i]
        listed = digests[cells[0][0]]
        if result is None:
            msg = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
            log.warning("%s: no result (%s)", task.label, msg)
            groups = sequences[cells[0][0]][3]
            got, read = [error_row(task, runs[ri][1], groups, msg) for _, ri in cells], listed
        else:
            got, read = result
        if read != listed:  # the data where the task ran is not the data listed: key the rows on it
            log.warning("%s: the sequence's content where the task ran (%s) differs from where it was "
                        "listed (%s): its rows are stored under the data they were computed from",
                        task.label, read[:12], listed[:12])
        items, item_runs = [], []
        for (si, ri), row in zip(cells, got, strict=True):
            rows[si][ri] = row
            ident = idents[si][ri] if read == listed else {**idents[si][ri], "data_sha256": read}
            items.append((row_key(ident), row))
            item_runs.append(ident)
            if row.get("error"):
                failed.append(f"{task.label}: {row['error']}")
        if store is not None:
            store.append(items, item_runs)
        bar.update(len(cells))
        bar.set_description(task.label)
        if fail_fast and failed:
            raise RuntimeError(f"fail-fast: {failed[0]}")

    try:
        engine.run(tasks, on_done)
    finally:
        bar.close()
    meta = {
        "fgfusion_version": __version__,
        "date_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "datasets": list(specs),
        "sequences": [name for _, _, name, _ in sequences],
        "methods": [{"name": m, "params": p} for m, p in runs],
        "calibration": calibration,
        "euler": euler,
        "provenance": {"code": code_identity(), "code_digest": code_digest(),
                       "data_sha256": {name: d for (_, _, name, _), d in zip(sequences, digests)}},
        "tasks": len(tasks),
        "resumed_rows": resumed,
        **engine.describe(),
    }
    if store is not None:
        meta["store"] = str(store.path)
    flat = [r for per_seq in rows for r in per_seq]
    assert all(r is not None for r in flat)
    return RunResult(flat, meta, [(spec, name, groups) for spec, _, name, groups in sequences])


def bench_parallel(specs: list[str], methods: list[tuple[str, dict]], *, workers: int | None = None,
                   scheduler: str | None = None, security=None, store: str | None = None, resume: bool = False,
                   calibration: str | None = None, slam: str | None = None, progress: bool | None = None,
                   fail_fast: bool = False) -> bench.BenchResult:
    """The bench through the engine: rows as :func:`fgfusion.bench.run_bench` gives them."""
    st = ResultStore(store, rows=resume) if store else None  # (without --resume: append only)
    with Engine(workers, scheduler, security=security) as engine:
        res = run_runs(specs, methods, engine=engine, calibration=calibration, slam=slam, store=st,
                       resume=resume, progress=progress, fail_fast=fail_fast)
    return bench.BenchResult(res.rows, res.meta)


def default_chunk(n_points: int, n_sequences: int, workers: int, cap: int = 200) -> int:
    """Grid points per task: about 20 tasks per worker (a balanced finish, few round trips), at
    most ``cap`` (≈ seconds of work for the fast filters: a kill loses at most that per worker)."""
    return max(1, min(n_points, cap, math.ceil(n_points * n_sequences / (20 * max(workers, 1)))))
