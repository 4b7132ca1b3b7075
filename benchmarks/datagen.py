"""datagen end to end: generate a dataset from a config with the simulator into a temporary folder, time it.

Prints one JSON object: episodes/s and transitions/s of the whole ``datagen.runner.generate`` call (simulation,
rendering, compression and writing; the first segment includes compiling the jitted reset/step and Warp's
kernels, so small runs understate the steady rate), bytes on disk per transition, wall time and the machine.
Example:

    python benchmarks/datagen.py --config configs/datagen/tiny.yaml
    python benchmarks/datagen.py --config configs/datagen/towel.yaml --episodes 64 --workers 2
    python benchmarks/datagen.py --config configs/datagen/towel.yaml --episodes 512 --workers 4 --backend ray
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from clothwm.hugepages import reexec_with_huge_pages  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs" / "datagen" / "tiny.yaml"))
    p.add_argument("--episodes", type=int, default=None, help="override the config's episode count")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (with ray: tasks in flight)")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="ray: segments as tasks of a local Ray instance, one GPU each where there are GPUs")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (YAML value), as `datagen run --set`; repeatable")
    p.add_argument("--out", default=None, help="write the dataset here and keep it (default: a temporary folder)")
    args = p.parse_args(argv)

    import os

    import jax

    from clothwm.config import load
    from datagen.config import DatagenConfig
    from datagen.runner import generate, local_gpus

    cfg = load(DatagenConfig, args.config, args.overrides)
    with tempfile.TemporaryDirectory(prefix="datagen-bench-") as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "ds"
        t0 = time.perf_counter()
        s = generate(cfg, out, episodes=args.episodes, workers=args.workers, backend=args.backend, progress=False)
        wall = time.perf_counter() - t0
    transitions = s.transitions_written
    print(json.dumps({
        "bench": "datagen",
        "config": os.path.relpath(args.config, ROOT) if Path(args.config).is_absolute() else args.config,
        "episodes": s.episodes_written,
        "transitions": transitions,
        "episode_steps": cfg.episode_steps,
        "image_size": cfg.image_size,
        "workers": args.workers,
        "backend": args.backend,
        "gpus": min(args.workers, len(local_gpus())) if args.workers > 1 else None,  # GPUs the workers use
        "episodes_per_s": s.episodes_written / wall,
        "transitions_per_s": transitions / wall,
        "bytes": s.bytes,
        "bytes_per_transition": s.bytes / transitions if transitions else None,
        "wall_s": round(wall, 2),
        "platform": jax.devices()[0].platform,
        "device": getattr(jax.devices()[0], "device_kind", ""),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
    }), flush=True)


if __name__ == "__main__":
    reexec_with_huge_pages()  # as the command lines do (clothwm/hugepages.py)
    main()
