"""Transparent huge pages for glibc's malloc, switched on before a command starts.

Why: XLA's CPU backend allocates a step's large temporaries (a training update's activations and gradients: GBs)
with malloc, and glibc serves every block above 32 MB with a fresh mmap, so each step faults in, and the kernel
zeroes, those GBs again in 4 kB pages. The glibc tunable ``glibc.malloc.hugetlb=1`` (glibc >= 2.35) makes malloc
ask for transparent huge pages, 2 MB per fault: on a 2-core AMD EPYC a full-size RSSM update went 11.2-13.6 s ->
8.7-9.2 s and a TSSM update 21.6 -> 17.4 s (docs/benchmarks.md). glibc reads tunables only when a process starts,
so a command line re-executes itself once with the tunable added. ``CLOTHWM_NO_HUGEPAGES=1`` turns this off.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

TUNABLE = "glibc.malloc.hugetlb=1"
OPT_OUT = "CLOTHWM_NO_HUGEPAGES"
THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def huge_page_env(environ, thp_mode: str, libc: str) -> dict | None:
    """The environment to re-execute with, or None when there is nothing to gain: opted out, the tunable already
    set, not glibc (``libc`` as ``os.confstr("CS_GNU_LIBC_VERSION")`` gives it, e.g. "glibc 2.36"), or the
    kernel's THP mode (the text of ``THP_MODE``, e.g. "always [madvise] never") is not madvise: ``always``
    already backs large mappings with huge pages, ``never`` forbids them."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    if environ.get(OPT_OUT) or TUNABLE in tunables.split(":"):
        return None
    if not libc.startswith("glibc") or "[madvise]" not in thp_mode:
        return None
    return dict(environ, GLIBC_TUNABLES=f"{tunables}:{TUNABLE}" if tunables else TUNABLE)


def reexec_with_huge_pages(argv=None) -> None:
    """Re-execute this process's command line with :data:`TUNABLE` set, if that helps (see the module doc).
    Call it first thing in a console script's ``main(argv)``, before anything is imported or printed; ``argv``
    given means a call from Python, not a command line, which is never re-executed."""
    if argv is not None or sys.platform != "linux":
        return
    try:
        mode, libc = THP_MODE.read_text(), os.confstr("CS_GNU_LIBC_VERSION") or ""
    except (OSError, ValueError):
        return
    env = huge_page_env(os.environ, mode, libc)
    if env is not None:
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
