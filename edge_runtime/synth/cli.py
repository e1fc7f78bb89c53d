"""`usv-train synth`: write a synthetic dataset in the WaterScenes layout."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from edge_runtime.synth.conditions import ALIASES, AXES, parse_condition_names
from edge_runtime.waterscenes.schema import DETECTION_CLASSES

if TYPE_CHECKING:
    from edge_runtime.synth.world import SyntheticWorld

SPLITS = ("train", "val", "test")


def parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WxH, for example 1920x1080 or 640x360") from None
    if width < 16 or height < 16:
        raise argparse.ArgumentTypeError(f"size {text!r} is too small: at least 16x16")
    return width, height


def parse_conditions(text: str) -> tuple[str, ...]:
    names = tuple(name.strip() for name in text.split(",") if name.strip())
    try:
        parse_condition_names(names)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return names


def parse_split(text: str) -> tuple[float, float, float]:
    try:
        shares = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"split {text!r} is not three numbers, for example 0.8,0.1,0.1") from None
    if len(shares) != 3 or any(s < 0 for s in shares) or abs(sum(shares) - 1.0) > 1e-6:
        raise argparse.ArgumentTypeError(
            f"split {text!r} must be three non-negative shares (train,val,test) adding up to 1, e.g. 0.8,0.1,0.1"
        )
    return shares  # type: ignore[return-value]


def assign_splits(frames: int, shares: tuple[float, float, float], seed: int) -> list[str]:
    """A split name per frame: exact counts (rounded), frames shuffled by the seed."""
    n_train = round(frames * shares[0])
    n_val = min(round(frames * shares[1]), frames - n_train)
    names = ["train"] * n_train + ["val"] * n_val + ["test"] * (frames - n_train - n_val)
    order = np.random.default_rng([seed, 7]).permutation(frames)
    return [names[i] for i in order]


def _condition_help() -> str:
    lines = [f"  {axis:<9} {', '.join(values)}" for axis, values in AXES.items()]
    aliases = ", ".join(f"{k}={v}" for k, v in ALIASES.items())
    return "\n".join(lines) + f"\n  aliases   {aliases}"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="write a synthetic camera + 4D radar dataset in the WaterScenes layout",
        description=f"""\
Generate N independent synthetic waterway frames (camera image, 4D radar
points with every WaterScenes column, radar accumulated over 3 and 5 frames,
calibration, boxes of the 7 classes ({', '.join(DETECTION_CLASSES)}),
semantic, free-space and waterline masks, conditions) and write them as a
WaterScenes dataset under ROOT, ready for `usv-train dataset check ROOT`.

Frame i is the same for the same --seed, whatever --frames is. Boxes and masks
come from the rendered geometry, so they are exact even where fog, night or
droplets hide an object from the camera: the radar still sees it.

--conditions restricts what is drawn. Names of one axis are drawn uniformly;
an axis no name mentions keeps its natural mix (mostly clear daytime):
{_condition_help()}
"clear" means neither fog nor droplets; rain comes with weather "rainy".""",
        epilog="""\
examples:
  usv-train synth --out data/synth --frames 2000 --seed 1
  usv-train synth --out data/night --frames 200 --conditions night,nightfall
  usv-train synth --out data/fog --frames 100 --conditions fog,droplets --size 960x540 --split 0,0,1""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", required=True, type=Path, metavar="ROOT",
                        help="dataset root to create (must be empty or not exist)")
    parser.add_argument("--frames", required=True, type=int, metavar="N", help="number of frames to write")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the world (default 0)")
    parser.add_argument("--size", type=parse_size, default=(1920, 1080), metavar="WxH",
                        help="image size (default 1920x1080, the real camera's)")
    parser.add_argument("--conditions", type=parse_conditions, default=None, metavar="LIST",
                        help="comma-separated condition names to draw from (default: the natural mix)")
    parser.add_argument("--split", type=parse_split, default=(0.8, 0.1, 0.1), metavar="TRAIN,VAL,TEST",
                        help="shares of the frames in train.txt, val.txt, test.txt (default 0.8,0.1,0.1)")
    parser.set_defaults(handler=run)


def write_frames(world: SyntheticWorld, root: Path, splits: Sequence[str]) -> dict[str, int]:
    """Frames 0..len(splits)-1 of ``world`` into a WaterScenes root, frame i in ``splits[i]``;
    returns the number of boxes per detection class."""
    from edge_runtime.waterscenes.writer import WaterScenesWriter

    counts = dict.fromkeys(DETECTION_CLASSES, 0)
    with WaterScenesWriter(root) as writer:
        for index in tqdm(range(len(splits)), desc="synth", unit="frame", file=sys.stderr):
            sample = world.frame(index)
            writer.write(sample, split=splits[index])
            for c in sample.boxes.classes:
                counts[DETECTION_CLASSES[c]] += 1
    return counts


def run(args: argparse.Namespace) -> int:
    from edge_runtime.synth.world import SynthConfig, SyntheticWorld

    root: Path = args.out
    if args.frames <= 0:
        print(f"usv-train synth: --frames must be positive, got {args.frames}", file=sys.stderr)
        return 2
    if args.seed < 0:
        print(f"usv-train synth: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        print(f"usv-train synth: {root} exists and is not an empty directory; pass a new or empty --out "
              "so that frames of two runs never mix", file=sys.stderr)
        return 2
    width, height = args.size
    world = SyntheticWorld(SynthConfig(width=width, height=height, seed=args.seed, conditions=args.conditions))
    splits = assign_splits(args.frames, args.split, args.seed)
    counts = write_frames(world, root, splits)
    per_split = ", ".join(f"{name} {splits.count(name)}" for name in SPLITS)
    print(f"wrote {args.frames} frames ({per_split}) of {width}x{height} to {root}")
    print("boxes: " + ", ".join(f"{name} {n}" for name, n in counts.items()))
    return 0
