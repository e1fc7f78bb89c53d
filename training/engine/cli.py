"""`usv-train train`: train ASY-VRNet from an experiment config, on one device or through torchrun.

torch is imported by the handler only, so `usv-train --help` stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from edge_runtime.cli_support import parse_hw
from training.engine.config import (
    CONFIG_DIR,
    DEVICES,
    PRECISIONS,
    RADAR_FRAME_CHOICES,
    ConfigError,
    ExperimentConfig,
    load_config,
    parse_assignment,
)

DESCRIPTION = f"""\
Train ASY-VRNet (detection + drivable-area segmentation) on a WaterScenes
dataset root. Settings come from an experiment config (TOML): a file, or the
name of a bundled one ({', '.join(sorted(p.stem for p in CONFIG_DIR.glob('*.toml')))}; {CONFIG_DIR}).
The options below override it; --set overrides any key.

The run folder (--out) receives:
  last.pt        the latest checkpoint (every epoch, and when --max-iters stops)
  best.pt        the checkpoint with the best validation score ([train] best_metric)
  metrics.jsonl  one row per epoch: loss terms, lr, task weights, log-variances,
                 validation metrics (metrics.csv holds the same rows)
  losses.png, metrics.png   the curves
  config.json    the full config of the run

--resume CKPT continues a run exactly where it stopped (weights, EMA,
optimiser, schedule, scaler, loss weighting, RNG, data order), by default with
the checkpoint's own config and in its folder. A resumed run may change only
how long and where it runs (--epochs, --max-iters, --device, --val-every).

Several GPUs (or CPU processes, gloo): launch through torchrun; --batch is
the global batch, split over the processes:
  torchrun --nproc_per_node 2 -m training.cli train --config paper --data ROOT --out runs/paper
"""

EXAMPLES = """\
exit status: 0 trained (or stopped by --max-iters), 1 training failed (a non-finite loss),
2 unusable arguments, config, checkpoint or data.

examples:
  usv-train train --config paper --data /data/WaterScenes --out runs/paper
  usv-train train --config cpu-small --data synth --out runs/smoke --max-iters 20
  usv-train train --config paper --data ROOT --out runs/r5 --radar-frames 5 --img-size 384x640
  usv-train train --config paper --data ROOT --out runs/mgda --set loss.weighting=mgda
  usv-train train --resume runs/paper/last.pt --data /data/WaterScenes
"""


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train ASY-VRNet from an experiment config; writes checkpoints, metrics and plots",
        description=DESCRIPTION,
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", metavar="FILE", help="experiment config: a TOML file or a bundled name "
                        "(required unless --resume, which defaults to the checkpoint's config)")
    parser.add_argument("--data", metavar="ROOT", required=True, type=Path, help="WaterScenes dataset root")
    parser.add_argument("--out", metavar="DIR", type=Path,
                        help="run folder (required unless --resume, which defaults to the checkpoint's folder)")
    parser.add_argument("--resume", metavar="CKPT", type=Path, help="continue the run of this checkpoint (last.pt)")
    parser.add_argument("--epochs", type=non_negative_int, metavar="N", help="epochs of the schedule")
    parser.add_argument("--batch", type=non_negative_int, metavar="N", help="global batch size (lr scales with it)")
    parser.add_argument("--img-size", metavar="HxW", type=parse_hw,
                        help="input height x width, multiples of 32 (e.g. 320x320, 384x640)")
    parser.add_argument("--max-iters", type=non_negative_int, metavar="N",
                        help="stop after N optimiser steps in all (smoke runs); the schedule still spans --epochs")
    parser.add_argument("--device", choices=DEVICES, help="where to train (auto: CUDA when there is one)")
    parser.add_argument("--precision", choices=PRECISIONS, help="auto: fp16 mixed precision on CUDA, fp32 on CPU")
    parser.add_argument("--radar-frames", type=int, choices=RADAR_FRAME_CHOICES, help="radar frames accumulated per map")
    parser.add_argument("--workers", type=non_negative_int, metavar="N", help="data-loading worker processes per process")
    parser.add_argument("--seed", type=non_negative_int, metavar="N", help="seed of weights, data order and augmentation")
    parser.add_argument("--val-every", type=non_negative_int, metavar="K", help="validate every K epochs (0: never)")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override any config key with a TOML value, e.g. --set optim.lr=0.02 (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (log files stay the same)")
    parser.set_defaults(handler=run)


def build_config(args: argparse.Namespace) -> ExperimentConfig:
    """The config file (or the checkpoint's), then the options, then --set, checked at the end."""
    if args.config is not None:
        config = load_config(args.config)
    elif args.resume is not None:
        from training.engine.checkpoint import load_checkpoint

        config = load_checkpoint(args.resume).config
    else:
        raise ConfigError("give --config FILE (or a bundled name such as paper or cpu-small), or --resume CKPT")
    tables = config.to_dict()
    options = {
        ("train", "epochs"): args.epochs,
        ("train", "batch"): args.batch,
        ("train", "max_iters"): args.max_iters,
        ("train", "device"): args.device,
        ("train", "precision"): args.precision,
        ("train", "seed"): args.seed,
        ("train", "val_every"): args.val_every,
        ("data", "radar_frames"): args.radar_frames,
        ("data", "workers"): args.workers,
        ("data", "input_size"): list(args.img_size) if args.img_size else None,
    }
    for (section, key), value in options.items():
        if value is not None:
            tables[section][key] = value
    for assignment in args.set:
        section, key, value = parse_assignment(assignment)
        tables[section][key] = value
    if args.no_progress:
        tables["train"]["progress"] = False
    return ExperimentConfig.from_dict(tables, source="the config with command-line overrides")


def run(args: argparse.Namespace) -> int:
    from edge_runtime.waterscenes.formats import FormatError
    from edge_runtime.waterscenes.reader import WaterScenes

    try:  # before torch loads: a wrong --data is said in a second, not after the import
        WaterScenes(args.data)
    except (FileNotFoundError, FormatError) as error:
        print(f"usv-train train: error: --data {error}", file=sys.stderr)
        return 2
    from training.engine.checkpoint import CheckpointError
    from training.engine.trainer import NonFiniteLossError, Trainer

    is_main = int(os.environ.get("RANK", "0")) == 0
    try:
        config = build_config(args)
        out = args.out if args.out is not None else (args.resume.parent if args.resume is not None else None)
        if out is None:
            raise ConfigError("give --out DIR: the run folder for checkpoints, metrics and plots")
        trainer = Trainer(config, args.data, out, resume=args.resume)
        result = trainer.fit()
    except (ConfigError, CheckpointError, FormatError, NonFiniteLossError, OSError, ValueError) as error:
        print(f"usv-train train: error: {error}", file=sys.stderr)
        return 1 if isinstance(error, NonFiniteLossError) else 2
    if is_main:
        how = "stopped by --max-iters" if result.stopped_by_max_iters else "finished"
        print(f"{how} after {result.steps} steps ({result.epochs_completed} full epochs)")
        print(f"last checkpoint: {result.last_checkpoint}")
        if result.best_checkpoint is not None:
            print(f"best checkpoint: {result.best_checkpoint} (score {result.best_metric:.4f})")
        else:
            print("best checkpoint: none (no validation score yet)")
        run_dir = result.run_dir
        print(f"metrics: {run_dir / 'metrics.jsonl'}, plots: {run_dir / 'losses.png'}, {run_dir / 'metrics.png'}")
    return 0
