"""The one decorator of the loop-safe compiled functions: numba without its runtime.

:func:`loop_safe` compiles a function as ``numba.njit(cache=True, nogil=True)`` does, and
without numba's runtime (NRT, the ``_nrt`` target option), for two reasons:

* **Loop safety is checked by the compiler.** Without the runtime a function cannot allocate:
  a loop-safe function that creates an array fails to compile, instead of allocating once per
  sample unnoticed.
* **No reference count per call.** With the runtime, every call that does not get inlined
  increments and decrements the reference count of each array argument, one atomic
  instruction each. An effects lane passes a dozen arrays a sample, and the batch's lanes are
  views of shared arrays, so two threads' atomics bounced one counter between the cores: that
  was most of an effects lane's time (``bench/kernel.py`` measures the lanes).

Callers compiled with the runtime pass arrays as usual; Python callers too (an array from
Python is then borrowed for the call, as it is with the runtime).
"""

from __future__ import annotations

from numba import njit

__all__ = ["loop_safe"]


def loop_safe(fn=None, *, inline: bool = False):
    """Compile ``fn`` (a function that allocates nothing) for the loop: cached, releasing the
    interpreter lock, without numba's runtime.

    Parameters
    ----------
    fn : function
        The function (``@loop_safe``), or None (``@loop_safe(inline=True)``).
    inline : bool
        Also inline it into every compiled caller, at numba's level (``inline="always"``): for a
        large function called once a sample with many array arguments, which LLVM would not
        inline and whose call would pass every argument's fields on the stack. Python callers
        call it as any other.
    """
    if fn is None:
        return lambda f: loop_safe(f, inline=inline)
    return njit(cache=True, nogil=True, _nrt=False, inline="always" if inline else "never")(fn)
