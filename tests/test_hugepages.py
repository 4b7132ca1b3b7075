"""Command lines re-execute themselves once with glibc's malloc on transparent huge pages (clothwm/hugepages.py)."""

import os
import subprocess
import sys

import pytest

from clothwm import hugepages
from clothwm.hugepages import OPT_OUT, TUNABLE, huge_page_env

MADVISE = "always [madvise] never"


def test_huge_page_env_adds_the_tunable_only_where_it_helps():
    assert huge_page_env({"A": "1"}, MADVISE, "glibc 2.36") == {"A": "1", "GLIBC_TUNABLES": TUNABLE}
    other = "glibc.malloc.arena_max=2"
    assert huge_page_env({"GLIBC_TUNABLES": other}, MADVISE, "glibc 2.36")["GLIBC_TUNABLES"] == f"{other}:{TUNABLE}"
    for environ, mode, libc in [
        ({"GLIBC_TUNABLES": f"{other}:{TUNABLE}"}, MADVISE, "glibc 2.36"),  # already set: no second exec
        ({OPT_OUT: "1"}, MADVISE, "glibc 2.36"),
        ({}, "[always] madvise never", "glibc 2.36"),  # the kernel backs large mappings with huge pages anyway
        ({}, "always madvise [never]", "glibc 2.36"),
        ({}, MADVISE, ""),  # not glibc (musl): no such tunable
    ]:
        assert huge_page_env(environ, mode, libc) is None, (environ, mode, libc)


@pytest.mark.skipif(sys.platform != "linux" or not hugepages.THP_MODE.exists()
                    or "[madvise]" not in hugepages.THP_MODE.read_text(), reason="needs Linux with THP on madvise")
def test_a_command_line_reexecutes_itself_with_the_tunable():
    code = ("import os, sys; from clothwm.hugepages import reexec_with_huge_pages; "
            "print('start', sys.argv[1:], flush=True); reexec_with_huge_pages(); "
            "print(os.environ.get('GLIBC_TUNABLES'), sys.argv[1:])")
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", OPT_OUT)}
    out = subprocess.run([sys.executable, "-c", code, "x", "--y"], env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    # printed twice before the exec (once per process), then the tunable and the same arguments after it
    assert out == ["start ['x', '--y']", "start ['x', '--y']", f"{TUNABLE} ['x', '--y']"]
    out = subprocess.run([sys.executable, "-c", code], env={**env, OPT_OUT: "1"}, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out == ["start []", "None []"]
    in_python = code.replace("reexec_with_huge_pages()", "reexec_with_huge_pages(['x'])")  # a main(argv) call
    out = subprocess.run([sys.executable, "-c", in_python], env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out == ["start []", "None []"]
