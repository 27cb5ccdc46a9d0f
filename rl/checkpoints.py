"""Orbax checkpoints of a PPO run: the trainer state's leaves plus JSON metadata (config, history).

A checkpoint folder (``out_dir/checkpoints``) keeps the last two steps. The state is saved as its
flat list of leaves (names ``00000``, ``00001``, …) and restored into the structure of an abstract
state (``jax.eval_shape`` of the trainer's init), so a checkpoint of another configuration is
refused by shape, not silently loaded. Metadata follows `hjb_toolkit.io`'s NaN convention.
"""

from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp

from hjb_toolkit.io import from_jsonable, to_jsonable
from rl.ppo import PPOConfig


def _manager(ckpt_dir: Path, create: bool) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=create, enable_async_checkpointing=False)
    return ocp.CheckpointManager(ckpt_dir.absolute(), options=options, item_names=("state", "meta"))


def _leaves(state) -> dict:
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(state))}


def _unreadable(out_dir: Path, e: Exception) -> ValueError:
    first = str(e).splitlines()[0] if str(e) else ""
    return ValueError(f"the checkpoint in {str(out_dir)!r} is unreadable ({type(e).__name__}: {first})")


def save(ckpt_dir: Path, step: int, state, meta: dict) -> None:
    """Save ``state`` (a pytree) and ``meta`` (JSON-able) as checkpoint ``step`` in ``ckpt_dir``."""
    with _manager(ckpt_dir, create=True) as mngr:
        mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_leaves(state)),
                                                meta=ocp.args.JsonSave(to_jsonable(meta))))
        mngr.wait_until_finished()


def has_checkpoint(out_dir: str | Path) -> bool:
    """Whether ``out_dir/checkpoints`` holds a saved step (what ``hjbtk train --resume`` continues from)."""
    ckpt_dir = Path(out_dir) / "checkpoints"
    if not ckpt_dir.is_dir():
        return False
    with _manager(ckpt_dir, create=False) as mngr:
        return mngr.latest_step() is not None


def load_meta(out_dir: str | Path) -> dict:
    """The metadata (config, history) of the latest checkpoint in ``out_dir``.

    Raises:
        ValueError: no checkpoint, or an unreadable one.
    """
    out_dir = Path(out_dir)
    if not has_checkpoint(out_dir):
        raise ValueError(f"no checkpoint to resume from in {str(out_dir)!r}")
    try:
        with _manager(out_dir / "checkpoints", create=False) as mngr:
            step = mngr.latest_step()
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:  # orbax raises many types for damaged files
        raise _unreadable(out_dir, e) from None
    if not isinstance(meta, dict) or "config" not in meta or "history" not in meta:
        raise ValueError(f"the checkpoint in {str(out_dir)!r} is unreadable (metadata incomplete)")
    return from_jsonable(meta)


def load_config(out_dir: str | Path) -> PPOConfig:
    """The PPOConfig of the run checkpointed in ``out_dir`` (ValueError if none)."""
    return PPOConfig.from_dict(load_meta(out_dir)["config"])


def restore(out_dir: Path, abstract_state) -> tuple[object, dict]:
    """(state shaped like ``abstract_state``, metadata) of the latest checkpoint in ``out_dir``.

    Raises:
        ValueError: no checkpoint, an unreadable one, or one whose leaves do not match.
    """
    meta = load_meta(out_dir)
    abstract = _leaves(abstract_state)
    try:
        with _manager(out_dir / "checkpoints", create=False) as mngr:
            step = mngr.latest_step()
            leaves = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
    except Exception as e:
        raise _unreadable(out_dir, e) from None
    if sorted(leaves) != sorted(abstract):
        raise ValueError(f"the checkpoint in {str(out_dir)!r} does not match this configuration's state")
    for k, ref in abstract.items():
        if tuple(leaves[k].shape) != tuple(ref.shape) or leaves[k].dtype != ref.dtype:
            raise ValueError(f"the checkpoint in {str(out_dir)!r} does not match this configuration's state "
                             f"(leaf {k}: {leaves[k].shape} {leaves[k].dtype} vs {ref.shape} {ref.dtype})")
    treedef = jax.tree.structure(abstract_state)
    state = jax.tree.unflatten(treedef, [jax.numpy.asarray(leaves[k]) for k in sorted(leaves)])
    return state, meta


__all__ = ["has_checkpoint", "load_config", "load_meta", "restore", "save"]
