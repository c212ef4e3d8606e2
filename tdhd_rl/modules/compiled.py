"""The denoiser's per-step head through ``torch.compile`` (``policy.set_compiled(True)``).

An Euler (or DDIM) loop calls the denoiser's head once per step, ten times a chunk, on a few
dozen tokens: on a CPU most of each call is the Python and dispatch overhead of its small ops,
which ``torch.compile`` (TorchInductor: one fused C++ kernel per group of ops) removes. Only the
head is compiled; the loop, the time conditioning and the prefix context stay eager, so the
sampler is still one Euler loop and a batch whose shape changes costs one more compilation (at
``dynamic=False``: one compiled graph per batch shape, the first call of each is slow).

The compiled function is not part of the module's state: it is dropped when the module is
pickled (a collector's worker process, ``copy.deepcopy``) and compiled again on the first call
there. The flag travels.
"""
from __future__ import annotations

import torch

__all__ = ["CompilableHead", "compiled"]


class CompilableHead:
    """Mixin for a denoiser whose per-step prediction is :meth:`eager_head`: :meth:`head` runs it
    compiled after :meth:`set_compiled` (``True``), eagerly otherwise (the default)."""

    #: whether :meth:`head` runs through ``torch.compile``
    compiled: bool = False
    _compiled_head = None

    def set_compiled(self, enabled: bool):
        """Run :meth:`head` through ``torch.compile`` from now on (or stop); returns self."""
        if not isinstance(enabled, bool):
            raise TypeError(f"set_compiled takes True or False, got {enabled!r}.")
        self.compiled = enabled
        self._compiled_head = None
        return self

    def head(self, x, cond, context):
        """The head's prediction at ``x`` (see :meth:`eager_head`), compiled when :attr:`compiled`."""
        if not self.compiled:
            return self.eager_head(x, cond, context)
        if self._compiled_head is None:
            self._compiled_head = torch.compile(self.eager_head, dynamic=False)
        return self._compiled_head(x, cond, context)

    def __getstate__(self):
        state = dict(super().__getstate__())  # nn.Module's
        state.pop("_compiled_head", None)  # compiled again, lazily, where it is unpickled
        return state


def compiled(policy, *, key: str = "compile"):
    """``policy.set_compiled(True)`` for an app's ``<key>=true``; a module that has no compiled
    path (e.g. a router of several policies) is refused, naming the setting. Returns the policy."""
    if not callable(getattr(policy, "set_compiled", None)):
        raise TypeError(f"{key}=true compiles a FlowMatchingPolicy's denoiser head; {type(policy).__name__} has no "
                        f"set_compiled: set {key}=false for it.")
    return policy.set_compiled(True)
