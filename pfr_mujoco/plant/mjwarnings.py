"""Capture MuJoCo's warnings instead of letting them land in ./MUJOCO_LOG.TXT.

MuJoCo's warning hook is process-global, so the capture is too: :func:`install` sets it once and
:func:`drain` hands the messages collected since the last call to the plant, which stores them in
its trace. Errors stay exceptions (the Python bindings raise them).
"""

from __future__ import annotations

import collections

import mujoco

_MESSAGES: collections.deque[str] = collections.deque(maxlen=1000)
_INSTALLED = [False]


def _on_warning(msg: str) -> None:
    _MESSAGES.append(str(msg).strip())


def install() -> None:
    """Route MuJoCo warnings into this module's buffer (idempotent)."""
    if not _INSTALLED[0]:
        mujoco.set_mju_user_warning(_on_warning)
        _INSTALLED[0] = True


def drain() -> list[str]:
    """Warnings collected since the last call."""
    out = list(_MESSAGES)
    _MESSAGES.clear()
    return out
