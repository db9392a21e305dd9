"""No rank waits forever: the collective timeouts of a multi-process run and the one line that names a failed rank.

A run of several processes ends as a whole, in bounded time, when one of its ranks fails, and says once which
rank and why (docs/training.md, "When a rank fails"):

- Two timeouts, as torchtitan's `comm.init_timeout_seconds` / `comm.train_timeout_seconds`: `comm.init_timeout_s`
  (300 s) bounds start-up, the first step, checkpoint writes and loads, validation and the export;
  `comm.train_timeout_s` (100 s) bounds every phase of the later steps (reading a batch, forward and backward,
  the step's agreement). Each is both the process group's collective timeout while it holds and the longest a
  rank may spend in one phase (`Watchdog.phase`, `mark`), a wait for the other ranks included.
- Every rank runs a small thread that publishes, every `HEARTBEAT_S`, what the rank is doing (its step and
  phase, since when, its host and pid) in a key-value store of its own on the launcher's rendezvous store
  (torchrun's TCPStore, MASTER_ADDR:MASTER_PORT), which outlives the workers.
- A phase that outlasts its timeout on a rank, or a collective that fails there (a peer's connection closed), ends
  the job: the rank reads every rank's record and names the one at fault: a rank that failed and said why; a rank
  silent for `SILENT_S` (killed, crashed or stopped: on this host it is then ended, SIGKILL, rather than left to
  the launcher's 30-s grace); or the rank behind the others (stuck in I/O, say), with its phase and for how long.
- A rank whose own code fails (an exception) records its line in the store before it prints it and ends at once
  (os._exit: no atexit handler or process-group teardown can hang it); the others, whose collectives then fail or
  whose thread sees the record, end quietly: one line for the whole job, whoever ends first, with exit status 1
  (the environment, core/cli.py) or the failing rank's own.
- The reporting rank also writes `<run>/failed.json` (rank, cause, exit status, the newest complete checkpoint),
  which launch/slurm/train.sbatch reads to requeue the job after an environment failure.

In one process there is nothing to wait for: every call here is a no-op and failures take core/cli.py's usual path.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import signal
import socket
import sys
import threading
import time
import traceback
from pathlib import Path

from core.cli import ENVIRONMENT, debug, one_line, status_of

HEARTBEAT_S = 2.0  # how often each rank publishes its record
SILENT_S = 12.0  # a rank with no record for this long is gone (killed, crashed) or stopped
_PREFIX = "xembody-watch"

# What a collective reports when a peer is gone or late (gloo's messages; NCCL's errors are DistError subclasses).
_PEER_WORDS = ("Connection closed by peer", "Connection reset by peer", "Timed out", "timed out", "Broken pipe",
               "NCCL", "gloo", "DistBackendError", "DistNetworkError")

_current: "Watchdog | None" = None


def current() -> "Watchdog | None":
    return _current


def mark(what: str) -> None:
    """This rank enters phase `what` of the current step or long phase (every rank passes the same marks in the same
    order: the others' records are compared by how many they passed)."""
    if _current is not None:
        _current.mark(what)


def is_collective_failure(exc: BaseException | None) -> bool:
    """Whether `exc` (or an exception it was raised from) is a collective that failed: a peer gone or late."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        name = type(exc).__name__
        if name.startswith("Dist") or (isinstance(exc, RuntimeError) and any(w in str(exc) for w in _PEER_WORDS)):
            return True
        failures = getattr(exc, "failures", None)  # torch.distributed.checkpoint's CheckpointException
        if isinstance(failures, dict) and failures and all(
                is_collective_failure(f[0] if isinstance(f, tuple) else f) for f in failures.values()):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _timedelta(seconds: float) -> datetime.timedelta:
    return datetime.timedelta(seconds=seconds)


def _set_collective_timeout(seconds: float) -> None:
    import torch.distributed as dist
    from torch.distributed import distributed_c10d as c10d

    if dist.is_initialized():
        c10d._set_pg_timeout(_timedelta(seconds))


def _process_state(pid: int) -> str | None:
    """The state letter of a process on this host (R, S, D, T, Z, ...), None when there is none."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


class Watchdog:
    """The watch of one rank of a multi-process run (see the module's doc). `start()` once the process group exists;
    `phase(...)` around what may take long; `mark(...)` inside a step; `train_timeouts()` after the first step;
    `failed(exc)` from the command's error handler; `stop()` at the end."""

    def __init__(self, *, rank: int, world: int, init_timeout_s: float, train_timeout_s: float,
                 run_dir: str | Path | None = None):
        self.rank, self.world = rank, world
        self.init_timeout_s, self.train_timeout_s = init_timeout_s, train_timeout_s
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.timeout_s = init_timeout_s  # the phase's bound now
        self.short_s = init_timeout_s  # what a step's phases get: init_timeout_s until the first step is done
        self.step: int | None = None
        self.what, self.since, self.seq = "start-up", time.time(), 0
        self._store = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ending = False
        self._failing_in: dict | None = None  # the record (and its bound) when an exception left the step

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Watchdog":
        global _current
        if self.world <= 1:
            return self
        import torch.distributed as dist

        restart = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
        try:
            client = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), is_master=False,
                                   timeout=_timedelta(30), wait_for_workers=False)
            self._store = dist.PrefixStore(f"{_PREFIX}/{restart}/", client)
        except (KeyError, ValueError, RuntimeError) as exc:  # no rendezvous store to reach: the watch still times
            print(f"rank {self.rank}: no rendezvous store for the watchdog ({one_line(exc)}); a failed rank is "
                  "still bounded by the collective timeouts but not named", file=sys.stderr, flush=True)
        _set_collective_timeout(self.init_timeout_s)
        self._publish()
        self._thread = threading.Thread(target=self._watch, name="xembody-watchdog", daemon=True)
        self._thread.start()
        _current = self
        return self

    def stop(self) -> None:
        global _current
        self._stop.set()
        if _current is self:
            _current = None

    # ------------------------------------------------------------------ what this rank is doing
    def mark(self, what: str, *, step: int | None = None, timeout_s: float | None = None) -> None:
        self.what, self.since, self.seq = what, time.time(), self.seq + 1
        if step is not None:
            self.step = step
        if timeout_s is not None:
            self.timeout_s = timeout_s

    def step_phase(self, step: int, what: str) -> None:
        """A phase of step `step` (the step's number, 1-based), bounded by the step timeout."""
        self.mark(what, step=step, timeout_s=self.short_s)

    @contextlib.contextmanager
    def phase(self, what: str, *, step: int | None = None, failing: bool = False):
        """Something long (a checkpoint, validation, the export): bounded by comm.init_timeout_s, as are the
        process group's collectives meanwhile. `failing`: while an exception is on its way to `failed`, which says
        where it was raised: the record keeps that place (only the bound is the long one)."""
        if self.world <= 1:
            yield
            return
        before = self.timeout_s
        if failing:
            self._failing_in = self._failing_in or dict(self._own(), timeout_s=self.timeout_s)
            self.since, self.timeout_s = time.time(), self.init_timeout_s
            _set_collective_timeout(self.init_timeout_s)
            yield
            return
        self.mark(what, step=step, timeout_s=self.init_timeout_s)
        _set_collective_timeout(self.init_timeout_s)
        yield  # on an exception the record stays where it was raised (what `failed` says)
        self.mark(f"after {what}", timeout_s=before)
        _set_collective_timeout(self.short_s)

    def train_timeouts(self) -> None:
        """After the first step: every later step's phases and collectives are bounded by comm.train_timeout_s."""
        if self.world > 1 and self.short_s != self.train_timeout_s:
            self.short_s = self.timeout_s = self.train_timeout_s
            _set_collective_timeout(self.train_timeout_s)

    def _where(self, record: dict) -> str:
        step = f"step {record['step']}, " if record.get("step") is not None else ""
        return f"{step}{record['what']}"

    # ------------------------------------------------------------------ the store
    def _call(self, name: str, *args):
        if self._store is None:
            return None
        with self._lock:
            try:
                return getattr(self._store, name)(*args)
            except Exception:  # noqa: BLE001 - the store is gone (the launcher died): the watch goes on without it
                return None

    def _publish(self) -> None:
        record = dict(t=time.time(), step=self.step, what=self.what, since=self.since, seq=self.seq,
                      host=socket.gethostname(), pid=os.getpid())
        self._call("set", f"rank/{self.rank}", json.dumps(record))

    def _records(self) -> dict[int, dict | None]:
        out = {}
        for r in range(self.world):
            raw = self._call("get", f"rank/{r}") if self._call("check", [f"rank/{r}"]) else None
            out[r] = json.loads(raw) if raw else None
        return out

    def _failure(self) -> dict | None:
        if not self._call("check", ["failure"]):
            return None
        raw = self._call("get", "failure")
        return json.loads(raw) if raw else None

    # ------------------------------------------------------------------ the thread
    def _watch(self) -> None:
        last, published = 0.0, self.seq
        while not self._stop.wait(0.5):
            now = time.time()
            if now - last >= HEARTBEAT_S or self.seq != published:  # a new phase is published within 0.5 s
                published = self.seq
                self._publish()
                last = now
            if self._ending:
                continue
            if self._failure() is not None:  # another rank failed and said so: end quietly, at once
                self._end(ENVIRONMENT)
            elapsed = now - self.since
            if elapsed > self.timeout_s:
                self._report(self._diagnose(f"rank {self.rank} waited {elapsed:.0f} s in {self._where(self._own())} "
                                            f"(the timeout there: {self._timeout_name()} {self.timeout_s:g} s)"),
                             ENVIRONMENT)

    def _own(self) -> dict:
        return dict(step=self.step, what=self.what, since=self.since, seq=self.seq)

    def _timeout_name(self, timeout_s: float | None = None) -> str:
        t = self.timeout_s if timeout_s is None else timeout_s
        return "comm.train_timeout_s" if t == self.train_timeout_s != self.init_timeout_s else "comm.init_timeout_s"

    # ------------------------------------------------------------------ finding the rank at fault
    def _diagnose(self, how: str, *, wait_s: float = 0.0) -> tuple[str, list[int]] | None:
        """(the line, the silent ranks on this host) naming the rank at fault, or None when one already said why.
        `wait_s`: how long to wait for a failed rank's record or for a silent one to show (a peer that just died)."""
        deadline = time.time() + wait_s
        while True:
            if self._failure() is not None:
                return None
            now = time.time()
            records = self._records()
            silent = {r: rec for r, rec in records.items() if r != self.rank and (
                rec is None or now - rec["t"] > SILENT_S or self._gone_here(rec))}
            if silent or now >= deadline:
                break
            time.sleep(0.5)
        host = socket.gethostname()
        if silent:
            r, rec = min(silent.items())
            if rec is None:
                return (f"rank {r} never reported to the watchdog ({how})", [])
            state = _process_state(rec["pid"]) if rec["host"] == host else None
            kind = {"T": "stopped (SIGSTOP or a debugger)", "t": "stopped (SIGSTOP or a debugger)",
                    "Z": "gone (killed or crashed)", None: "gone (killed or crashed)" if rec["host"] == host
                    else "stopped or gone"}.get(state, "not answering")
            local = [q for q, v in silent.items()
                     if v is not None and v["host"] == host and _process_state(v["pid"]) not in (None, "Z")]
            more = f" (also silent: ranks {sorted(set(silent) - {r})})" if len(silent) > 1 else ""
            return (f"rank {r} ({rec['host']} pid {rec['pid']}) is {kind}: no sign of it for {now - rec['t']:.0f} s, "
                    f"last seen in {self._where(rec)}{more}; {how}", [q for q in local])
        live = {r: rec for r, rec in records.items() if rec is not None}
        live[self.rank] = dict(self._own(), host=host, pid=os.getpid(), t=now)
        low = min(rec["seq"] for rec in live.values())
        behind = sorted(r for r, rec in live.items() if rec["seq"] == low)
        if len(behind) < len(live):
            r = behind[0]
            rec = live[r]
            more = f" (with ranks {behind[1:]})" if len(behind) > 1 else ""
            return (f"rank {r} ({rec['host']} pid {rec['pid']}) is stuck in {self._where(rec)} for "
                    f"{now - rec['since']:.0f} s{more}, the other ranks are past it; {how}", [])
        return (f"no rank stands out: every rank is in {self._where(live[self.rank])}; {how}", [])

    @staticmethod
    def _gone_here(rec: dict) -> bool:
        """A rank on this host whose process has ended or is stopped (no need to wait for its record to age)."""
        return rec["host"] == socket.gethostname() and _process_state(rec["pid"]) in (None, "Z", "T", "t")

    # ------------------------------------------------------------------ ending the job
    def _report(self, found: tuple[str, list[int]] | None, status: int) -> None:
        """Say `found`'s line once for the whole job (the first rank to take the ticket), record it, end."""
        self._ending = True
        if found is None:
            self._end(ENVIRONMENT)
        line, to_kill = found
        first = self._call("add", "tickets", 1)
        if first in (None, 1):
            self._call("set", "failure", json.dumps(dict(rank=self.rank, line=line)))
            if status == ENVIRONMENT:  # what launch/slurm/train.sbatch requeues on
                self._write_record(line, status)
            # From the line's start: rank 0's progress bar may be mid-line on the same stderr (\r, as the bar's own).
            print(f"\rerror: {line}", file=sys.stderr, flush=True)
            for q in to_kill:  # a stopped rank on this host would only wait for the launcher's SIGKILL
                rec = (self._records().get(q) or {})
                if rec.get("pid"):
                    with contextlib.suppress(OSError):
                        os.kill(rec["pid"], signal.SIGKILL)
        self._end(status)

    def failed(self, exc: BaseException, *, foreseen: bool) -> None:
        """This rank's command failed with `exc`: when it is a collective's failure (a peer gone or late) name the
        rank at fault, else record and say this rank's own line (`foreseen`: one the command reports in one line; else
        a bug, with its traceback); end the process (exit status: core/cli.py's for a foreseen one, else 1). Never
        returns in a multi-process run."""
        if self.world <= 1:
            return
        self._ending = True
        # The launcher SIGTERMs the other ranks once one has ended; this one ends by itself, after saying why.
        with contextlib.suppress(ValueError):  # not the main thread
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        where = self._failing_in or dict(self._own(), timeout_s=self.timeout_s)  # where it was raised
        if is_collective_failure(exc):
            said = re.sub(r"^\[[^\]]*\] ", "", one_line(exc))[:300]  # gloo's source location first
            how = (f"seen by rank {self.rank} in {self._where(where)} as: {said} (the timeout there: "
                   f"{self._timeout_name(where['timeout_s'])} {where['timeout_s']:g} s)")
            self._report(self._diagnose(how, wait_s=SILENT_S + 2), ENVIRONMENT)
        if debug() or not foreseen:
            traceback.print_exception(exc, file=sys.stderr)
        status = status_of(exc) if foreseen else ENVIRONMENT
        text = one_line(exc)
        # A collective decision names its ranks itself, as does a message that starts with this rank.
        who = ("" if getattr(exc, "collective", False) or text.startswith(f"rank {self.rank}:")
               else f"rank {self.rank}: ")
        self._report((f"{who}{text} (in {self._where(where)})", []), status)

    def _write_record(self, line: str, status: int) -> None:
        if self.run_dir is None:
            return
        latest = None
        with contextlib.suppress(OSError):
            name = (self.run_dir / "checkpoints" / "latest").read_text().strip()
            latest = str(self.run_dir / "checkpoints" / name)
        with contextlib.suppress(OSError):
            (self.run_dir / "failed.json").write_text(json.dumps(dict(
                rank=self.rank, cause=line, status=status, step=self.step, checkpoint=latest)) + "\n")

    def _end(self, status: int) -> None:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(status)


