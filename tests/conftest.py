"""Test-session settings.

XLA's CPU backend compiles at LLVM's -O0 here: the tests' tiny models spend most of their time compiling, not
running (one tiny RSSM evaluation program: 14.7 s at the default level, 3.1 s at 0). Set before JAX starts a
backend, and inherited by the command lines the tests run as subprocesses. An explicit level in XLA_FLAGS wins.
Only compile and run speed change, and no test measures speed.
"""

import os

_FLAG = "--xla_backend_optimization_level=0"
if _FLAG.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FLAG}".strip()
