"""Checkpoints of a gradient run: the optimiser state and history as JSON, with the config that wrote them.

A checkpoint records the config that shapes the run (:meth:`gen3jax.tuning.config.TuneConfig.checkpoint_config`)
and its :func:`config_hash`, so that a resume with another config is refused before any evaluation.
"""

from __future__ import annotations

import hashlib
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gen3jax.files import write_text_atomic
from gen3jax.tuning import params
from gen3jax.types import Gen3jaxError


class CheckpointMismatchError(Gen3jaxError, ValueError):
    """A checkpoint that another tuning config wrote (or one with no config record): not resumable."""


def config_hash(config: dict) -> str:
    """SHA-256 (hex) of a JSON object, keys sorted: how a checkpoint names the run config that wrote it."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode("utf-8")).hexdigest()


def save_checkpoint(path, theta, opt_state, it: int, best_theta, best_loss: float, losses: list, env_steps: int,
                    config: dict | None = None, iterates: list | None = None, finished: bool = False):
    """Write the optimiser state to ``path`` atomically (JSON: theta, Adam moments as flat lists, history).

    ``config``: a JSON object of what shapes the run
    (:meth:`gen3jax.tuning.config.TuneConfig.checkpoint_config`), stored with its :func:`config_hash` so
    that a resume with another config is refused. ``iterates``: the thetas (JSON) of the iterations so far
    (:attr:`gen3jax.tuning.optimize.History.iterates`), for the selection of a resumed run. ``finished``:
    the optimiser stopped before its budget (:func:`gen3jax.tuning.gradient.lbfgs`); a resume evaluates
    nothing more.
    """
    leaves = [np.asarray(x).tolist() for x in jax.tree.leaves(opt_state)]
    doc = dict(iteration=it, theta=params.theta_to_json(theta), best_theta=params.theta_to_json(best_theta),
               best_loss=best_loss, losses=losses, env_steps=env_steps, opt_state=leaves,
               iterates=list(iterates or []), finished=bool(finished))
    if config is not None:
        doc.update(config=config, config_sha256=config_hash(config))
    write_text_atomic(path, json.dumps(doc))


def read_checkpoint(path) -> dict:
    try:
        doc = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"checkpoint {path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"checkpoint {path}: not a tuning checkpoint (a JSON object)")
    return doc


def check_checkpoint_config(path, config: dict) -> None:
    """Return if the checkpoint at ``path`` was written with ``config`` (:func:`save_checkpoint`).

    Raises:
      CheckpointMismatchError: it records another config (the message names the fields that differ), or none
        (written by an older gen3jax: its config is unknown).
    """
    doc = read_checkpoint(path)
    config = json.loads(json.dumps(config))  # tuples as lists, as stored
    if doc.get("config_sha256") == config_hash(config):
        return
    hint = "resume with the config that wrote it, or tune into another output folder"
    if "config_sha256" not in doc:
        raise CheckpointMismatchError(f"checkpoint {path} records no tuning config (written by an older gen3jax), "
                                      f"so it cannot be checked against this one; {hint}")
    theirs = doc.get("config") if isinstance(doc.get("config"), dict) else {}
    differ = sorted(k for k in set(config) | set(theirs) if config.get(k) != theirs.get(k)) or ["(unknown)"]
    raise CheckpointMismatchError(f"checkpoint {path} was written by another tuning config "
                                  f"(different {', '.join(differ)}); {hint}")


def load_checkpoint(path, spec: params.TuneSpec, opt_state_like, dtype, config: dict | None = None):
    """``(theta, opt_state, iteration, best_theta, best_loss, losses, env_steps)`` from :func:`save_checkpoint`.

    Raises:
      ValueError: not a checkpoint of this optimiser state; with ``config``, one written by another
        config (:func:`check_checkpoint_config`).
    """
    if config is not None:
        check_checkpoint_config(path, config)
    doc = read_checkpoint(path)
    treedef = jax.tree.structure(opt_state_like)
    like = jax.tree.leaves(opt_state_like)
    try:
        if len(like) != len(doc["opt_state"]):
            raise ValueError(f"checkpoint {path}: optimiser state does not match this configuration")
        leaves = [jnp.asarray(np.asarray(v), jnp.asarray(x).dtype).reshape(jnp.shape(x))
                  for v, x in zip(doc["opt_state"], like, strict=True)]
        return (params.theta_from_json(spec, doc["theta"], dtype), jax.tree.unflatten(treedef, leaves),
                int(doc["iteration"]), params.theta_from_json(spec, doc["best_theta"], dtype), float(doc["best_loss"]),
                list(doc["losses"]), int(doc["env_steps"]))
    except (KeyError, TypeError) as err:
        raise ValueError(f"checkpoint {path}: not a tuning checkpoint ({type(err).__name__}: {err})") from None
