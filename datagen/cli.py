"""``datagen`` command line: ``run``, ``verify`` and ``info`` (each with ``--help``).

User errors (bad config key, corrupt or mismatched dataset, bad arguments) print one line and exit 1.
"""

from __future__ import annotations

import argparse
import json
import sys

from clothwm.config import ConfigError, load
from clothwm.hugepages import reexec_with_huge_pages


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="datagen", description="Synthesise, check and summarise cloth datasets.")
    sub = p.add_subparsers(dest="command", required=True, metavar="{run,verify,info}")

    r = sub.add_parser("run", help="generate (or resume) a dataset",
                       description="Generate the missing segments of a dataset; rerun to resume after a crash.")
    r.add_argument("--config", required=True, help="YAML file, e.g. configs/datagen/tiny.yaml")
    r.add_argument("--out", required=True, help="dataset folder (created if missing)")
    r.add_argument("--episodes", type=int, help="override the config's episode count (a dataset may grow)")
    r.add_argument("--workers", type=int, default=1, help="local worker processes (ray: max tasks in flight)")
    r.add_argument("--gpus", default="auto", metavar="auto|none|0,1,...",
                   help="GPUs the local workers are spread over, worker k on the k-th mod their number (default: "
                        "CUDA_VISIBLE_DEVICES, else every GPU nvidia-smi lists)")
    r.add_argument("--shard-index", type=int, default=0, help="this shard (segments with i %% n == index)")
    r.add_argument("--num-shards", type=int, default=1, help="number of shards")
    r.add_argument("--backend", choices=("local", "ray"), default="local")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (YAML value), e.g. --set policy.noisy_oracle_std=0.2; repeatable")
    r.add_argument("--producer", default=None, metavar="MODULE:FUNCTION",
                   help="segment producer (default: datagen.episodes:produce_segment, the simcloth episodes)")
    r.add_argument("--ray-address", default=None, help="Ray cluster address (default: RAY_ADDRESS or local)")
    r.add_argument("--ray-num-gpus", type=float, default=None,
                   help="GPUs per Ray task (default: 1 on a cluster with GPUs, else 0)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")

    v = sub.add_parser("verify", help="recompute checksums and check schema, ranges and counts",
                       description="Check every segment; exit 1 naming each bad segment.")
    v.add_argument("path")
    v.add_argument("--checksums-only", action="store_true", help="skip the value-range checks (faster)")
    v.add_argument("--strict", action="store_true", help="treat warnings (incomplete dataset, leftovers) as errors")

    i = sub.add_parser("info", help="print a summary and optionally write a contact sheet",
                       description="Episodes, transitions, policy mix, NC distribution, size on disk.")
    i.add_argument("path")
    i.add_argument("--sheet", metavar="PNG", help="write a contact sheet of sampled trajectories")
    i.add_argument("--sheet-episodes", type=int, default=6, help="episodes (rows) on the sheet")
    i.add_argument("--sheet-frames", type=int, default=8, help="observations per row")
    i.add_argument("--seed", type=int, default=0, help="which episodes the sheet samples")
    i.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def _gpus(spec: str) -> list[str] | None:
    """``--gpus``: None = detect, [] = pin nothing, else the listed CUDA device ids."""
    if spec == "auto":
        return None
    if spec == "none":
        return []
    ids = [d.strip() for d in spec.split(",")]
    if not all(ids):
        raise ConfigError(f"--gpus: expected auto, none or comma-separated GPU ids such as 0,1; got {spec!r}")
    return ids


def _run(args) -> int:
    from datagen.config import DatagenConfig
    from datagen.runner import generate

    cfg = load(DatagenConfig, args.config, args.overrides)
    ray_options = {}
    if args.ray_num_gpus is not None:
        ray_options["num_gpus"] = args.ray_num_gpus
    summary = generate(cfg, args.out, producer=args.producer, episodes=args.episodes, workers=args.workers,
                       shard_index=args.shard_index, num_shards=args.num_shards, backend=args.backend,
                       progress=not args.no_progress, ray_options=ray_options or None,
                       ray_address=args.ray_address, gpus=_gpus(args.gpus))
    for note in summary.notes:
        print(f"datagen: {note}", file=sys.stderr)
    print(summary.line())
    return 0


def _verify(args) -> int:
    from datagen.verify import verify_dataset

    report = verify_dataset(args.path, check_values=not args.checksums_only)
    for line in report.lines():
        print(line)
    return 0 if report.ok and not (args.strict and report.warnings) else 1


def _info(args) -> int:
    from datagen.info import contact_sheet, format_summary, summarize
    from datagen.store import open_dataset

    ds = open_dataset(args.path)
    s = summarize(ds)
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    if args.sheet:
        out = contact_sheet(ds, args.sheet, episodes=args.sheet_episodes, frames=args.sheet_frames, seed=args.seed)
        print(f"contact sheet: {out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    reexec_with_huge_pages(argv)
    from datagen.store import DatasetError

    args = _parser().parse_args(argv)
    try:
        return {"run": _run, "verify": _verify, "info": _info}[args.command](args)
    except (ConfigError, DatasetError, ValueError, OSError) as e:
        print(f"datagen {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"datagen {args.command}: interrupted (committed segments are kept; rerun to resume)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
