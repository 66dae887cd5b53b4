"""Checkpoints of a run directory (docs/reliability.md): orbax checkpoints under `checkpoints/N`
(N = tasks done) of the state the remaining tasks need plus the metrics rows so far,
each with a content-hash manifest; `newest_intact` finds the one to resume from."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import pathlib
import re
import sys
import time

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from msmar_jax.runs import integrity

CHECKPOINTS = "checkpoints"
DAMAGED = "checkpoints.damaged"  # where --resume moves the checkpoints it skips


class TrainingFailure(RuntimeError):
    """A run-time failure (non-finite values, a damaged checkpoint): exit status 1."""


def checkpoint_steps(ckpt_dir: pathlib.Path) -> list[int]:
    """Steps N of every `checkpoints/N` entry, finished or not (orbax's own temporaries,
    `N.orbax-checkpoint-tmp-*`, are not steps), newest first."""
    if not ckpt_dir.is_dir():
        return []
    return sorted((int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()), reverse=True)


def flat_nonempty(tree) -> dict:
    """{path: leaf} of the leaves with elements (orbax cannot save zero-size arrays, which
    the obstacle-free stage-1 env state has)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): x for p, x in leaves if math.prod(x.shape) > 0}


def unflat(target, flat: dict):
    """The inverse of flat_nonempty against an abstract target (empty leaves as zeros)."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(target)
    leaves = [
        flat[jax.tree_util.keystr(p)] if math.prod(x.shape) > 0 else jnp.zeros(x.shape, x.dtype)
        for p, x in paths
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def write_reason(exc: BaseException) -> str:
    """The operating system's reason a write failed ("No space left on device"), found in
    the exception chain or in tensorstore's message (`os_error_code='28'`); else the
    exception's type and the start of its message."""
    seen = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno:
            return os.strerror(seen.errno)
        code = re.search(r"os_error_code='(\d+)'", str(seen))
        if code:
            return os.strerror(int(code.group(1)))
        seen = seen.__cause__ or seen.__context__
    return f"{type(exc).__name__}: {str(exc)[:200]}"


@contextlib.contextmanager
def _quiet_orbax():
    """orbax logs a failed write's traceback (absl logging) before raising it; the error
    reaches the user as one line instead."""
    log = logging.getLogger("absl")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


@contextlib.contextmanager
def _late_loop_errors_dropped():
    """When a save fails, tensorstore's write threads still finish the abandoned writes
    and report each to orbax's event loop, closed by then: each prints a "RuntimeError:
    Event loop is closed" traceback as an unraisable exception, some while the failure is
    still being raised. Those (and only those) are dropped from the start of a save, and
    for the rest of the process once one failed, so the failure reaches the user as its
    one line."""
    previous = sys.unraisablehook

    def hook(unraisable):
        value = unraisable.exc_value
        if not (isinstance(value, RuntimeError) and str(value) == "Event loop is closed"):
            previous(unraisable)

    sys.unraisablehook = hook
    yield  # an exception leaves the hook in place: the late reports come after it
    sys.unraisablehook = previous


def on_one_device(tree):
    """`tree`'s ShapeDtypeStructs, those without a sharding given the first local
    device's."""
    here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def give(a):
        if isinstance(a, jax.ShapeDtypeStruct) and a.sharding is None:
            return jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=here)
        return a

    return jax.tree.map(give, tree)


class Checkpoints:
    """The checkpoints of one run directory; `keep` are steps never deleted (stage ends,
    so later runs can start from this run's stages: `msmar train --from`)."""

    def __init__(self, run_dir: pathlib.Path, keep: list[int]):
        self.run_dir = run_dir
        self.dir = run_dir / CHECKPOINTS
        self.keep = keep

    def manager(self) -> ocp.CheckpointManager:
        """The newest two checkpoints, and every step of `keep`."""
        from orbax.checkpoint import checkpoint_managers as cm

        policy = cm.AnyPreservationPolicy([cm.LatestN(2), cm.CustomSteps(steps=self.keep)])
        options = ocp.CheckpointManagerOptions(
            create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True,
            preservation_policy=policy,
        )  # fmt: skip
        return ocp.CheckpointManager(self.dir, options=options)

    def save(self, mngr, done: int, state: dict, meta: dict) -> None:
        items = {"meta": ocp.args.JsonSave(meta)}
        if state:
            items["state"] = ocp.args.StandardSave(flat_nonempty(state))
        try:
            with _quiet_orbax(), _late_loop_errors_dropped():
                mngr.save(done, args=ocp.args.Composite(**items), force=True)
                mngr.wait_until_finished()
            integrity.write_manifest(self.dir / str(done))
        except Exception as exc:  # a full disk, a file-size limit, permissions, ...
            raise TrainingFailure(
                f"cannot write the checkpoint {self.dir / str(done)}: {write_reason(exc)}; "
                "the checkpoints before it are kept (--resume continues from the newest)"
            ) from exc

    def read_meta(self, mngr, step: int) -> dict:
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as exc:  # orbax raises many types for damaged files
            raise TrainingFailure(f"{self.dir / str(step)}: damaged checkpoint, metadata "
                                  f"unreadable ({type(exc).__name__})") from exc  # fmt: skip
        return meta["meta"]

    def read_state(self, mngr, step: int, target: dict) -> dict:
        """The state saved at `step`, restored against the abstract `target`; a leaf
        without a sharding is read onto the first local device, whatever devices wrote
        it (orbax otherwise refuses a checkpoint written on another device count)."""
        try:
            args = ocp.args.StandardRestore(flat_nonempty(on_one_device(target)))
            restored = mngr.restore(step, args=ocp.args.Composite(state=args))
            return dict(unflat(target, restored["state"]))
        except Exception as exc:
            raise TrainingFailure(
                f"{self.dir / str(step)}: checkpoint state does not match the config or "
                f"is damaged ({type(exc).__name__})"
            ) from exc

    def newest_intact(self) -> int | None:
        """The newest checkpoint whose files match their content hashes. Newer ones that
        are damaged, empty or unfinished are moved to checkpoints.damaged/ (kept, not
        deleted), each named on stderr with the reason. None if there are no checkpoints;
        TrainingFailure if there are some but none is intact (never a silent restart)."""
        steps = checkpoint_steps(self.dir)
        skipped = []
        for step in steps:
            why = integrity.problem(self.dir / str(step))
            if why is None:
                break
            skipped.append((step, why))
        else:
            if steps:
                listed = "; ".join(f"{self.dir / str(s)}: {w}" for s, w in skipped)
                raise TrainingFailure(f"no intact checkpoint to resume from ({listed})")
            return None
        for bad, why in skipped:
            dest = self.run_dir / DAMAGED / f"{bad}-{time.strftime('%Y%m%d-%H%M%S')}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            (self.dir / str(bad)).rename(dest)
            print(f"msmar: skipped {self.dir / str(bad)} ({why}); moved it to {dest}",
                  file=sys.stderr, flush=True)  # fmt: skip
        if skipped:
            print(f"msmar: resuming from {self.dir / str(step)}", file=sys.stderr)
        return step
