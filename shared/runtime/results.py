"""Per-run result folders and results over Zenoh (issue 13).

Every run has one id on every host, derived from its start message (the leader's epoch and the run's
nonce): `run_id()`. A process given `--runs-dir DIR` writes its results to `DIR/<run-id>/ROLE.json`
(+ `.npz`), never overwriting another run; `DIR/latest` points at the newest.

Each process serves what it wrote on a queryable (`ResultsServer`, key `teleop/<name>/results/<role>/**`,
access-controlled in deploy/zenoh/mtls/router.json5):

  teleop/<name>/results/<role>/index               -> {"role", "runs": [run ids, oldest first]}
  teleop/<name>/results/<role>/<run-id>/<stem>     -> {"json": ROLE.json text, "npz": bytes | None}

`collect()` is the other side (`teleop summarize --session NAME --connect ENDPOINT`): it asks every
live process for its index, picks the run, and writes the files into `parts/` as if copied by hand.
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

RUN_ID_RE = re.compile(r"^\d{8}-\d{6}-[0-9a-f]{8}$")
MAX_RUNS_SERVED = 50  # the newest; older runs stay on disk
LATEST = "latest"


def run_id(epoch: float, nonce: bytes) -> str:
    """The run's id, the same on every host: the start's UTC time (leader's clock) and 8 hex digits of
    the run's nonce (of the epoch for a run without one), e.g. 20261213-201502-3fa9c1d2."""
    tag = nonce if nonce else repr(float(epoch)).encode()
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime(epoch)) + "-" + hashlib.sha256(tag).hexdigest()[:8]


def stems_in(folder: Path, role: str) -> list[str]:
    """The result stems of `role` in a run folder: ROLE, ROLE-2, ... (a restarted channel)."""
    pat = re.compile(rf"^{re.escape(role)}(-\d+)?$")
    try:
        return sorted(p.stem for p in folder.glob("*.json") if pat.match(p.stem))
    except OSError:
        return []


def free_stem(folder: Path, role: str) -> str:
    """ROLE, or ROLE-N for the first N >= 2 not taken: a process that (re)joins a run never overwrites
    what another instance wrote."""
    if not (folder / f"{role}.json").exists():
        return role
    n = 2
    while (folder / f"{role}-{n}.json").exists():
        n += 1
    return f"{role}-{n}"


def open_run_folder(runs_dir: Path, rid: str, role: str) -> tuple[Path, str]:
    """Make DIR/<run-id>/, claim a stem in it (a placeholder file, so two instances never pick the
    same) and point DIR/latest at it. Returns (folder, stem)."""
    folder = runs_dir / rid
    folder.mkdir(parents=True, exist_ok=True)
    stem = free_stem(folder, role)
    while True:
        try:
            fd = os.open(folder / f"{stem}.json", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            stem = free_stem(folder, role)
            continue
        os.write(fd, b'{"partial": true, "steps": 0}\n')
        os.close(fd)
        break
    tmp = runs_dir / f".latest-{os.getpid()}"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(rid)
    os.replace(tmp, runs_dir / LATEST)
    return folder, stem


def latest_run(runs_dir: Path) -> str | None:
    try:
        rid = os.readlink(runs_dir / LATEST)
    except OSError:
        return None
    return rid if RUN_ID_RE.match(rid) else None


@dataclass
class ResultsServer:
    """Serves this role's result files on `<prefix>/results/<role>/**` from the run folders under
    `roots` (a --runs-dir) and the single folders in `runs` (an --out DIR of a known run). Bad
    queries and unreadable files are counted in `errors`, never raised into Zenoh's thread."""

    prefix: str
    role: str
    roots: list[Path] = field(default_factory=list)
    runs: dict[str, Path] = field(default_factory=dict)
    served: int = 0
    errors: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    _queryable: Any = field(default=None, repr=False)

    def declare(self, session: Any) -> ResultsServer:
        self._queryable = session.declare_queryable(f"{self.prefix}/results/{self.role}/**", self._on_query)
        return self

    def add_run(self, rid: str, folder: Path) -> None:
        with self._lock:
            self.runs[rid] = folder

    def folders(self) -> dict[str, Path]:
        """run id -> folder, oldest first, at most MAX_RUNS_SERVED."""
        with self._lock:
            found = dict(self.runs)
            roots = list(self.roots)
        for root in roots:
            try:
                for p in root.iterdir():
                    if RUN_ID_RE.match(p.name) and p.is_dir() and not p.is_symlink():
                        found.setdefault(p.name, p)
            except OSError:
                continue
        return dict(sorted(found.items())[-MAX_RUNS_SERVED:])

    def _on_query(self, query: Any) -> None:
        try:
            self.answer(str(query.key_expr), query.reply)
        except Exception:  # noqa: BLE001 - a query must never raise into Zenoh; counted
            self.errors += 1

    def answer(self, selector: str, reply: Any) -> int:
        """Reply to one query whose key expression is `selector`: the index and every file it
        intersects. Returns how many replies were sent."""
        import zenoh

        qke = zenoh.KeyExpr(selector)
        base = f"{self.prefix}/results/{self.role}"
        folders = self.folders()
        sent = 0
        if qke.intersects(zenoh.KeyExpr(f"{base}/index")):
            reply(f"{base}/index", msgpack.packb({"role": self.role, "runs": list(folders)}, use_bin_type=True))
            sent += 1
        for rid, folder in folders.items():
            for stem in stems_in(folder, self.role):
                key = f"{base}/{rid}/{stem}"
                if not qke.intersects(zenoh.KeyExpr(key)):
                    continue
                try:
                    doc = (folder / f"{stem}.json").read_bytes()
                    npz = folder / f"{stem}.npz"
                    blob = npz.read_bytes() if npz.exists() else None
                except OSError:
                    self.errors += 1
                    continue
                reply(key, msgpack.packb({"json": doc, "npz": blob}, use_bin_type=True))
                sent += 1
        self.served += sent
        return sent

    def close(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None


class CollectError(RuntimeError):
    pass


def _get(session: Any, selector: str, timeout_s: float) -> list[tuple[str, Any]]:
    import zenoh

    out = []
    for reply in session.get(selector, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        try:
            out.append((str(reply.ok.key_expr), msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)))
        except Exception:  # noqa: BLE001 - an unreadable reply is skipped (and said, below)
            out.append((str(reply.ok.key_expr), None))
    return out


def choose_run(indexes: dict[str, list[str]]) -> str | None:
    """The newest run that both the operator and the slave hold; else the newest that either holds;
    else the newest any role holds (run ids sort by their start time)."""
    op, sl = set(indexes.get("operator", [])), set(indexes.get("slave", []))
    for pool in (op & sl, op | sl, {r for runs in indexes.values() for r in runs}):
        if pool:
            return max(pool)
    return None


def collect(session: Any, name: str, parts: Path, run: str | None = None, timeout_s: float = 10.0,
            expect: tuple[str, ...] = ("operator", "slave")) -> tuple[str, list[str]]:
    """Fetch one run's results from the live processes of session `name` into `parts/`. Returns
    (run id, stems written). Raises CollectError with what is missing and what to check."""
    prefix = f"teleop/{name}"
    indexes: dict[str, list[str]] = {}
    end = time.monotonic() + timeout_s
    # ask again until every expected role answered: a --repeat service is between two session processes
    # for about a second after each run, and nothing serves its results then
    while True:
        for key, doc in _get(session, f"{prefix}/results/*/index", min(2.0, timeout_s)):
            if isinstance(doc, dict) and isinstance(doc.get("runs"), list):
                indexes[key.split("/")[-2]] = [str(r) for r in doc["runs"] if RUN_ID_RE.match(str(r))]
        if set(expect) <= set(indexes) or time.monotonic() >= end:
            break
        time.sleep(0.3)
    if not indexes:
        raise CollectError(f"no process answered on {prefix}/results/*/index within {timeout_s:g} s: are the "
                           f"operator, channel and slave of session {name!r} still up (--serve-results S, or "
                           "--repeat) and was each given --out or --runs-dir? Is this certificate allowed to "
                           "query results (the viewer's and the operator's are)?")
    if run is None:
        run = choose_run(indexes)
        if run is None:
            raise CollectError(f"the processes of {name!r} answered ({', '.join(sorted(indexes))}) but hold no run yet")
    elif not RUN_ID_RE.match(run):
        raise CollectError(f"--run {run!r} is not a run id (like 20261213-201502-3fa9c1d2)")
    parts.mkdir(parents=True, exist_ok=True)
    stems: list[str] = []

    def absent() -> list[str]:
        return [r for r in expect if r not in {s.split("-")[0] for s in stems}]

    while True:
        for key, doc in _get(session, f"{prefix}/results/*/{run}/*", max(1.0, min(timeout_s, end - time.monotonic()))):
            stem = key.split("/")[-1]
            if not isinstance(doc, dict) or not isinstance(doc.get("json"), bytes) or \
                    not re.match(r"^[a-z]+(-\d+)?$", stem):
                continue
            if stem in stems:  # asked again, or two servers of one file: the first wins
                continue
            (parts / f"{stem}.json").write_bytes(doc["json"])
            if isinstance(doc.get("npz"), bytes):
                (parts / f"{stem}.npz").write_bytes(doc["npz"])
            stems.append(stem)
        if not absent() or time.monotonic() >= end:
            break
        time.sleep(0.3)
    if absent():
        absent_roles = absent()
        said = ", ".join(f"{r} {'has' if run in runs else 'lacks'} it" for r, runs in sorted(indexes.items()))
        raise CollectError(f"run {run}: no results from {', '.join(absent_roles)} within {timeout_s:g} s "
                           f"(answered: {said})")
    return run, sorted(stems)
