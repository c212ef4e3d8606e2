"""Observation modes: which groups of entries an env publishes and a policy reads.

``"image"`` is the three camera views (the VLA path the paper evaluates), ``"state"`` the
tracked object state a tracker reports (``keys.TRACKED``, ``keys.TRACKED_VALID``; no camera
rendered) and ``"image+state"`` both. Proprioception (``keys.STATE``) and the instruction are
there in every mode. A policy checkpoint records the mode it reads
(:attr:`tdhd_rl.modules.PolicyConfig.observation`); the apps build the env a checkpoint needs
from it (:func:`env_observation`).

>>> observation_groups("image+state")
('image', 'state')
>>> env_observation("state", None, checkpoint="p.pt")
'state'
>>> env_observation("state", "image+state", checkpoint="p.pt")   # more than it reads is fine
'image+state'
>>> env_observation("state", "image", checkpoint="p.pt")
Traceback (most recent call last):
...
ValueError: checkpoint p.pt reads observation 'state' but env.observation='image' has no 'state' (the tracked object state): set env.observation=state, or leave it unset (null): the checkpoint's mode is the default.
"""
from __future__ import annotations

__all__ = ["GROUPS", "OBSERVATION_MODES", "check_env_serves", "check_observation_mode", "env_observation", "mode_parts",
           "observation_groups", "require_entries", "union_mode"]

GROUPS = ("image", "state")  #: the optional groups, in the order a mode's name lists them
OBSERVATION_MODES = ("image", "state", "image+state")  #: every observation mode, in one place
_DESCRIBED = {"image": "the camera views", "state": "the tracked object state"}


def check_observation_mode(mode, *, name: str = "observation") -> str:
    """``mode`` if it is one of :data:`OBSERVATION_MODES`, else a ``ValueError`` naming ``name``
    (where the value came from) and the valid modes."""
    if not isinstance(mode, str) or mode not in OBSERVATION_MODES:
        raise ValueError(f"{name}: unknown observation mode {mode!r}; choose one of {list(OBSERVATION_MODES)}.")
    return mode


def mode_parts(mode, *, name: str = "observation") -> tuple[bool, bool]:
    """``(images, tracked)``: whether ``mode`` carries the camera views and the tracked object
    state (checked as :func:`check_observation_mode` does)."""
    groups = observation_groups(check_observation_mode(mode, name=name))
    return "image" in groups, "state" in groups


def observation_groups(mode: str) -> tuple[str, ...]:
    """The groups of ``mode``: ``("image",)``, ``("state",)`` or ``("image", "state")``."""
    check_observation_mode(mode)
    return tuple(g for g in GROUPS if g in mode.split("+"))


def union_mode(*modes: str) -> str:
    """The smallest mode that holds every group of ``modes``."""
    groups = {g for m in modes for g in observation_groups(m)}
    return "+".join(g for g in GROUPS if g in groups)


def env_observation(policy_mode: str, env_mode: str | None, *, checkpoint, key: str = "env.observation") -> str:
    """The observation mode of the env a checkpoint reading ``policy_mode`` runs in.

    ``env_mode`` None (not set): the checkpoint's own mode. Set: it must hold every group the
    checkpoint reads (a superset is fine: the policy ignores the rest), else a ``ValueError``
    naming both sides."""
    check_observation_mode(policy_mode, name=f"the observation mode of checkpoint {checkpoint}")
    if env_mode is None:
        return policy_mode
    check_observation_mode(env_mode, name=key)
    missing = [g for g in observation_groups(policy_mode) if g not in observation_groups(env_mode)]
    if missing:
        lacks = " and ".join(f"{g!r} ({_DESCRIBED[g]})" for g in missing)
        raise ValueError(
            f"checkpoint {checkpoint} reads observation {policy_mode!r} but {key}={env_mode!r} has no {lacks}: "
            f"set {key}={policy_mode}, or leave it unset (null): the checkpoint's mode is the default."
        )
    return env_mode


def require_entries(available, needed, *, reader: str, source: str, hint: str = "") -> None:
    """A ``ValueError`` naming ``source`` (a dataset, an env) and every entry of ``needed`` that
    is not in ``available`` (its keys), when ``reader`` (a policy config, a checkpoint) needs it.

    >>> require_entries([("observation", "state")], [("observation", "tracked")],
    ...                 reader="policy.observation='state'", source="the dataset data/needle")
    Traceback (most recent call last):
    ...
    ValueError: policy.observation='state' reads ('observation', 'tracked') but the dataset data/needle has no such entry.
    """
    have = set(available)
    missing = [k for k in needed if k not in have]
    if missing:
        entries = ", ".join(map(str, missing))
        raise ValueError(f"{reader} reads {entries} but {source} has no such entr{'y' if len(missing) == 1 else 'ies'}"
                         f"{': ' + hint if hint else ''}.")


def check_env_serves(env, config, *, checkpoint, observation: str) -> None:
    """A ``ValueError`` when ``env`` (built with ``observation``) publishes no entry the policy of
    ``checkpoint`` (its :class:`~tdhd_rl.modules.PolicyConfig` ``config``) reads: an env that
    ignored the mode it was asked for fails here, before the first chunk."""
    require_entries(env.observation_spec.keys(True, True), config.observation_keys(),
                    reader=f"checkpoint {checkpoint} (observation {config.observation!r})",
                    source=f"the env it was given (observation={observation!r})")
