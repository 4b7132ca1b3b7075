"""``simcloth`` command line: ``simcloth demo`` renders a scripted crumple -> fold -> flatten episode."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from clothwm.hugepages import reexec_with_huge_pages

FOLDS = {  # (source keypoint, destination keypoint) of the demo's fold, per garment
    "towel": ("corner_00", "corner_11"),
    "rect": ("corner_00", "corner_11"),
    "tshirt": ("cuff_left", "hem_right"),
    "longsleeve": ("cuff_left", "hem_right"),
    "trousers": ("leg_outer_left", "waist_right"),
    "dress": ("hem_left", "shoulder_right"),
}


def demo(args) -> Path:
    import jax

    import simcloth
    from simcloth import policies, video

    overrides = {}
    if args.spacing is not None:
        overrides["garment_params"] = {"resolution": int(round(0.4 / args.spacing)) + 1} if args.garment == "towel" \
            else {"spacing": args.spacing}
    env = simcloth.make_env(args.garment, num_envs=1, init="crumpled", **overrides)
    t0 = time.time()
    print(f"simcloth demo: {args.garment} with {env.num_particles} particles, crumpling ...", flush=True)
    state = env.reset(jax.random.key(args.seed))
    frames = []

    def add(positions, tip, gap, action, text):
        img = np.asarray(env.render_frame(state.params, positions, tip, gap, size=args.size, supersample=1))[0]
        if action is not None:
            img = video.draw_action(img, action)
        frames.append(video.caption(img, text))

    rest_tip = np.asarray(state.info["gripper_tip"])
    rest_gap = np.asarray(state.info["gripper_gap"])
    for _ in range(args.fps // 2):
        add(np.asarray(state.x), rest_tip, rest_gap, None, f"crumpled  NC={float(state.metrics['nc'][0]):.2f}")
    src, dst = FOLDS[args.garment]
    plan = [("fold", lambda s: policies.fold_action(env, s, src, dst))]
    plan += [("flatten", lambda s: policies.flatten_action(env, s))] * args.flatten_steps
    for i, (name, policy) in enumerate(plan):
        action = np.asarray(policy(state))
        new, rec = env.step_with_frames(state, action, every=args.every)
        for f in range(len(rec["positions"])):
            add(rec["positions"][f], rec["tip"][f], rec["gap"][f], action[0],
                f"{i + 1}: {name}  NC={float(state.metrics['nc'][0]):.2f}")
        state = new
        print(f"  action {i + 1} ({name}): NC {float(state.metrics['nc'][0]):.3f}", flush=True)
    for _ in range(args.fps):
        add(np.asarray(state.x), np.asarray(state.info["gripper_tip"]), np.asarray(state.info["gripper_gap"]), None,
            f"done  NC={float(state.metrics['nc'][0]):.2f}")
    out = video.write_mp4(args.out, np.stack(frames), fps=args.fps)
    if args.strip:
        import cv2

        pick = np.linspace(0, len(frames) - 1, 6).astype(int)
        Path(args.strip).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.strip), np.concatenate([frames[i] for i in pick], axis=1)[..., ::-1])
        print(f"wrote {args.strip}")
    print(f"wrote {out} ({len(frames)} frames, {out.stat().st_size / 1e6:.1f} MB) in {time.time() - t0:.0f} s")
    return out


def main(argv=None) -> int:
    reexec_with_huge_pages(argv)
    parser = argparse.ArgumentParser(prog="simcloth", description="Batched Warp cloth + MuJoCo gripper simulator.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="render a scripted crumple -> fold -> flatten episode to an H.264 mp4")
    p.add_argument("--garment", default="towel", choices=["towel", "rect", "tshirt", "longsleeve", "trousers", "dress"])
    p.add_argument("--out", default="demo.mp4", help="output mp4 path (default: demo.mp4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=256, help="video frame size in pixels")
    p.add_argument("--fps", type=int, default=20)
    p.add_argument("--every", type=int, default=3, help="record every N control steps")
    p.add_argument("--flatten-steps", type=int, default=3)
    p.add_argument("--strip", default=None, help="also write a PNG strip of 6 frames here")
    p.add_argument("--spacing", type=float, default=0.02,
                   help="particle spacing in metres (coarser = faster; default 0.02 keeps the demo under a minute "
                        "on a laptop CPU)")
    args = parser.parse_args(argv)
    try:
        demo(args)
    except (ValueError, OSError) as e:
        print(f"simcloth {args.command}: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
