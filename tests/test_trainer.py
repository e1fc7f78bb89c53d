"""The trainer and `usv-train train`: it learns, it resumes bit for bit, the uncertainty weights
learn, the run folder holds what it promises, and bad configs and checkpoints are refused by name.

Runs are tiny (nano at 64x64, batch 2, a handful of steps) on a dataset written here: two hand-made
frames with large, plainly coloured objects (learnable in a few dozen steps) plus `usv-train synth`
frames for the end-to-end command.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from edge_runtime.waterscenes.schema import DETECTION_CLASSES, SEMANTIC_CLASSES, Boxes, Calibration, RadarPoints, Sample
from edge_runtime.waterscenes.writer import WaterScenesWriter
from training.engine.checkpoint import CheckpointError, load_checkpoint, load_for_inference
from training.engine.config import ConfigError, ExperimentConfig, load_config, parse_assignment
from training.engine.ema import ModelEMA
from training.engine.optim import WarmupCosineSchedule, build_optimizer, warmup_cosine_factor
from training.cli import main as usv_train
from training.engine.trainer import NonFiniteLossError, Trainer, train

BIN = Path(sys.executable).parent
ONE_THREAD = {**os.environ, "OMP_NUM_THREADS": "1"}
SIZE = 64
# (class name, xyxy, BGR colour): big blocks on the water, a few anchors each at stride 8
OBJECTS = (("boat", (6, 26, 30, 50), (40, 40, 220)), ("buoy", (38, 30, 58, 54), (30, 220, 230)))


def frame(index: int) -> Sample:
    """A 64x64 frame: sky, water, two objects (mirrored on odd frames), radar returns on them."""
    image = np.zeros((SIZE, SIZE, 3), np.uint8)
    image[: SIZE // 3] = (200, 170, 140)
    image[SIZE // 3 :] = (120, 80, 30)
    semantic = np.full((SIZE, SIZE), SEMANTIC_CLASSES.index("background"), np.uint8)
    semantic[SIZE // 3 :] = SEMANTIC_CLASSES.index("water")
    boxes, classes, points = [], [], []
    for name, (x1, y1, x2, y2), colour in OBJECTS:
        if index % 2:
            x1, x2 = SIZE - x2, SIZE - x1
        image[y1:y2, x1:x2] = colour
        semantic[y1:y2, x1:x2] = SEMANTIC_CLASSES.index(name)
        boxes.append((x1, y1, x2, y2))
        classes.append(DETECTION_CLASSES.index(name))
        for u in np.linspace(x1 + 1, x2 - 1, 4):
            points.append((20.0 + index, 1.5, 0.0, 0.5, 30.0, u, (y1 + y2) / 2))
    r, doppler, azimuth, elevation, power, u, v = np.array(points).T
    radar = RadarPoints.from_columns(
        timestamp=np.zeros_like(r), range=r, doppler=doppler, azimuth=azimuth, elevation=elevation, power=power,
        u=u, v=v, x=np.zeros_like(r), y=np.zeros_like(r), z=r,
    )
    calib = Calibration(np.eye(4), np.array([[50.0, 0, 32, 0], [0, 50.0, 32, 0], [0, 0, 1, 0]]))
    return Sample(
        frame_id=f"{index:05d}", image=image, radar=radar, calib=calib, boxes=Boxes(np.array(boxes), np.array(classes)),
        timestamp=1_664_246_698.0 + index, semantic=semantic,
        conditions={"time": "daytime", "lighting": "normal", "weather": "sunny", "waterway": "river"},
    )


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """One torch thread: on a shared 2-core machine, two spinning OpenMP threads per step run ~10x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def blocks_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 training frames (3 steps of batch 2 an epoch) and 2 validation frames."""
    root = tmp_path_factory.mktemp("blocks")
    with WaterScenesWriter(root) as writer:
        for index in range(8):
            writer.write(frame(index), "train" if index < 6 else "val")
    return root


def tiny_config(**train: object) -> ExperimentConfig:
    config = load_config("cpu-small")
    config = config.replace("data", input_size=[SIZE, SIZE]).replace("ema", tau=5.0)
    return config.replace("train", batch=2, epochs=3, val_every=0, progress=False, **train)


def test_bundled_configs_hold_the_paper_recipe() -> None:
    paper = load_config("paper")
    assert paper.model.name == "asy-vrnet-nano" and paper.data.input_size == (320, 320)
    assert (paper.train.epochs, paper.train.batch) == (100, 16)
    assert paper.optim.name == "sgd" and paper.optim.momentum == 0.937 and paper.optim.nesterov and paper.optim.weight_decay == 5e-4
    assert math.isclose(paper.optim.lr * paper.optim.min_lr_ratio, 1e-4) and paper.optim.warmup_epochs == 3
    assert (paper.ema.decay, paper.ema.tau) == (0.9999, 2000) and paper.loss.weighting == "uncertainty"
    small = load_config("cpu-small")
    assert small.train.device == "cpu" and small.data.input_size[0] < paper.data.input_size[0]


def test_config_errors_name_the_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "typo.toml"
    path.write_text("[train]\nepoch = 3\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r'typo\.toml: train\.epoch: unknown key; did you mean "epochs"\?'):
        load_config(path)
    path.write_text("[train]\nbatch = 'sixteen'\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r'typo\.toml: train\.batch: expected an integer, got "sixteen"'):
        load_config(path)
    path.write_text("[data]\ninput_size = [320, 300]\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="multiples of 32"):
        load_config(path)
    path.write_text("[data.revp]\nrange_max = 100\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r'typo\.toml: data\.revp\.range_max: unknown key; did you mean "range_max_m"'):
        load_config(path)
    path.write_text("[optim]\nname = 'adam'\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"\[optim\] name = 'adam'.*sgd, adamw"):
        load_config(path)
    path.write_text("[train\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"typo\.toml: not valid TOML.*line 1"):
        load_config(path)
    with pytest.raises(ConfigError, match="neither a file nor a bundled config.*cpu-small.*paper"):
        load_config("no-such-config")
    assert parse_assignment("train.grad_clip=5") == ("train", "grad_clip", 5)
    assert parse_assignment("train.device=cpu") == ("train", "device", "cpu")
    with pytest.raises(ConfigError, match="SECTION.KEY=VALUE"):
        parse_assignment("grad_clip=5")


def test_config_round_trips_through_plain_data() -> None:
    config = load_config("paper").replace("model", switches={"use_rim": False}).replace("data", radar_frames=5)
    again = ExperimentConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config


def test_schedule_warms_up_linearly_then_follows_the_cosine_to_the_floor() -> None:
    warmup, total, floor = 10, 110, 0.01
    factors = [warmup_cosine_factor(step, warmup, total, floor) for step in range(total + 5)]
    assert factors[:warmup] == pytest.approx([(s + 1) / warmup for s in range(warmup)])
    assert factors[warmup] == pytest.approx(1.0)
    assert factors[warmup + 50] == pytest.approx(floor + (1 - floor) * 0.5)  # half way down the cosine
    assert factors[total] == pytest.approx(floor) and factors[-1] == pytest.approx(floor)
    assert all(a >= b for a, b in zip(factors[warmup:], factors[warmup + 1 :]))


def test_weight_decay_only_on_weights_and_schedule_state_restores() -> None:
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    extra = [torch.nn.Parameter(torch.zeros(4))]
    config = load_config("paper")
    optimizer = build_optimizer(model, extra, config.optim, batch=16)
    groups = {group["name"]: group for group in optimizer.param_groups}
    assert groups["weights"]["params"] == [model[0].weight] and groups["weights"]["weight_decay"] == 5e-4
    assert groups["no_decay"]["weight_decay"] == 0 and groups["loss_weighting"]["weight_decay"] == 0
    assert len(groups["no_decay"]["params"]) == 3 and groups["loss_weighting"]["params"] == extra
    assert groups["weights"]["initial_lr"] == pytest.approx(0.01 * 16 / 64)
    assert optimizer.defaults["nesterov"] and optimizer.defaults["momentum"] == 0.937

    schedule = WarmupCosineSchedule(optimizer, warmup_steps=5, total_steps=50, min_ratio=0.01)
    for _ in range(7):
        schedule.step()
    other = WarmupCosineSchedule(build_optimizer(model, extra, config.optim, 16), 5, 50, 0.01)
    other.load_state_dict(schedule.state_dict())
    assert other.last_lr() == schedule.last_lr() == pytest.approx(0.0025 * warmup_cosine_factor(7, 5, 50, 0.01))


def test_adamw_moves_small_gradient_parameters_by_the_lr() -> None:
    """AdamW's step is about lr whatever the gradient's scale, SGD's is lr times it: the reason to
    offer AdamW for short runs, where 1e-5 layer scales with tiny gradients stay asleep under SGD.
    Under AdamW the loss weighting's log-variances get ten times the lr, to settle within a warm-up."""
    config = load_config("paper")
    steps = {}
    for name in ("sgd", "adamw"):
        block = torch.nn.Module()
        block.layer_scale = torch.nn.Parameter(torch.full((4,), 1e-5))
        log_vars = torch.nn.Parameter(torch.zeros(4))
        optim = dataclasses.replace(config.optim, name=name, weight_decay=0.0)
        optimizer = build_optimizer(block, [log_vars], optim, batch=64)
        lrs = {group["name"]: group["initial_lr"] for group in optimizer.param_groups}
        assert lrs == ({"no_decay": 0.01, "loss_weighting": 0.1} if name == "adamw" else {"no_decay": 0.01, "loss_weighting": 0.01})
        for _ in range(10):
            optimizer.zero_grad()
            (1e-4 * block.layer_scale.sum() + log_vars.sum()).backward()  # 1e-4: a sleeping block's gradient
            optimizer.step()
        steps[name] = float((1e-5 - block.layer_scale.detach()).mean())
        if name == "adamw":
            assert isinstance(optimizer, torch.optim.AdamW) and optimizer.defaults["betas"] == (0.937, 0.999)
            assert float(-log_vars.detach().mean()) == pytest.approx(10 * 0.1, rel=0.05)
    assert steps["adamw"] == pytest.approx(10 * 0.01, rel=0.05)  # ten steps of lr
    assert steps["sgd"] < 1e-3 * steps["adamw"]  # momentum included, SGD moved it 5e-5


def test_ema_ramps_its_decay_and_averages() -> None:
    model = torch.nn.Linear(2, 1, bias=False)
    ema = ModelEMA(model, decay=0.9, tau=2.0)
    with torch.no_grad():
        model.weight.fill_(1.0)
    start = ema.module.weight.clone()
    ema.update(model)
    decay = 0.9 * (1 - math.exp(-1 / 2.0))
    assert ema.current_decay() == pytest.approx(decay)
    assert torch.allclose(ema.module.weight, decay * start + (1 - decay))
    assert not ema.module.training and not ema.module.weight.requires_grad


def test_overfits_a_tiny_batch(blocks_root: Path, tmp_path: Path) -> None:
    """120 steps on one batch of two frames: the unweighted sum of the four losses more than halves
    (the mean of the last 5 steps against the first; the recipe's SGD, no warm-up).

    lr 1e-3: at 5e-3 the losses spike as SimOTA reassigns, so whether 40 steps halved them was a
    coin toss over seeds (4 of 8 failed); at 1e-3 they fall smoothly (0.4 of the start here)."""
    config = tiny_config().replace("data", augment=False).replace(
        "optim", lr=0.001, lr_reference_batch=2, warmup_epochs=0.0, min_lr_ratio=1.0
    )
    trainer = Trainer(config, blocks_root, tmp_path / "run")
    batch = next(iter(trainer.train_loader))
    sums = []
    for _ in range(120):
        result = trainer.train_step(batch)
        sums.append(sum(result[task] for task in ("box", "obj", "cls", "seg")))
    assert all(math.isfinite(s) for s in sums)
    assert np.mean(sums[-5:]) < 0.5 * sums[0], sums


def test_bf16_autocast_step_on_cpu_keeps_float32_weights(blocks_root: Path, tmp_path: Path) -> None:
    trainer = Trainer(tiny_config(precision="bf16"), blocks_root, tmp_path / "run")
    assert trainer.autocast_dtype == torch.bfloat16 and not trainer.scaler.is_enabled()
    before = [p.detach().clone() for p in trainer.model.parameters()]
    result = trainer.train_step(next(iter(trainer.train_loader)))
    assert all(math.isfinite(result[task]) for task in ("box", "obj", "cls", "seg", "total"))
    assert all(p.dtype == torch.float32 for p in trainer.model.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))
    with pytest.raises(ConfigError, match="fp16.*needs CUDA"):
        Trainer(tiny_config(precision="fp16"), blocks_root, tmp_path / "fp16")


@pytest.mark.parametrize("weighting", ["manual", "gradnorm", "mgda"])
def test_every_weighting_trains(weighting: str, blocks_root: Path, tmp_path: Path) -> None:
    """GradNorm and MGDA take per-task gradients over the last shared layer the trainer picks."""
    config = tiny_config().replace("loss", weighting=weighting).replace("data", augment=False)
    trainer = Trainer(config, blocks_root, tmp_path / "run")
    assert (trainer.shared is None) == (weighting == "manual")
    start = trainer.weighting.weights()
    result = trainer.train_step(next(iter(trainer.train_loader)))
    assert math.isfinite(result["total"]) and set(start) == {"box", "obj", "cls", "seg"}
    if weighting == "manual":
        assert trainer.weighting.weights() == start == {"box": 1.0, "obj": 2.0, "cls": 2.0, "seg": 5.0}
    else:  # learned (GradNorm) or recomputed per step (MGDA) from the task gradients
        assert trainer.weighting.weights() != start


def test_a_non_finite_loss_stops_training_and_names_the_frames(blocks_root: Path, tmp_path: Path) -> None:
    trainer = Trainer(tiny_config(), blocks_root, tmp_path / "run")
    batch = next(iter(trainer.train_loader))
    batch.radar[0, :, 0, 0] = float("nan")  # one corrupt radar pixel
    before = [p.detach().clone() for p in trainer.model.parameters()]
    with pytest.raises(NonFiniteLossError, match=rf"step 1 \(epoch 1\): the loss is nan.*{batch.frame_ids[0]}"):
        trainer.train_step(batch)
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.model.parameters()))  # no step taken


def test_resume_is_exact(blocks_root: Path, tmp_path: Path) -> None:
    """4 steps straight == 2 steps + resume + 2 steps, with augmentation on, across an epoch end
    (3 steps an epoch): weights, EMA, momentum, schedule, loss weighting and logs all agree."""
    config = tiny_config(deterministic=True)
    straight = train(config.replace("train", max_iters=4), blocks_root, tmp_path / "straight")
    first = train(config.replace("train", max_iters=2), blocks_root, tmp_path / "halves")
    assert first.stopped_by_max_iters and load_checkpoint(first.last_checkpoint).step_in_epoch == 2
    halves = train(config.replace("train", max_iters=4), blocks_root, tmp_path / "halves", resume=first.last_checkpoint)
    a, b = load_checkpoint(straight.last_checkpoint), load_checkpoint(halves.last_checkpoint)
    assert (a.step, a.epoch, a.step_in_epoch) == (b.step, b.epoch, b.step_in_epoch) == (4, 1, 1)
    for key in ("model", "ema", "weighting"):
        assert getattr(a, key).keys() == getattr(b, key).keys()
        for name in getattr(a, key):
            assert torch.equal(getattr(a, key)[name], getattr(b, key)[name]), (key, name)
    momenta_a = [s["momentum_buffer"] for s in a.optimizer["state"].values()]
    momenta_b = [s["momentum_buffer"] for s in b.optimizer["state"].values()]
    assert len(momenta_a) == len(momenta_b) > 0 and all(torch.equal(x, y) for x, y in zip(momenta_a, momenta_b))
    assert a.scheduler == b.scheduler and a.ema_updates == b.ema_updates == 4
    # the log holds one row per epoch, the interrupted epoch's partial row replaced
    rows_a = [json.loads(line) for line in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    rows_b = [json.loads(line) for line in (tmp_path / "halves" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows_b] == [r["epoch"] for r in rows_a] == [1, 2]
    assert rows_b[0]["loss/total"] == rows_a[0]["loss/total"] and rows_b[1]["partial"]
    # the uncertainty weighting learned: its log-variances left 0 and are logged every epoch
    log_var = a.weighting["log_var"]
    assert log_var.shape == (4,) and bool((log_var != 0).all())
    assert [rows_a[-1][f"log_var/{task}"] for task in ("box", "obj", "cls", "seg")] == pytest.approx(log_var.tolist())


def test_resume_refuses_a_changed_recipe_and_a_fresh_run_refuses_an_old_folder(blocks_root: Path, tmp_path: Path) -> None:
    run = train(tiny_config(max_iters=1), blocks_root, tmp_path / "run")
    changed = tiny_config(max_iters=2).replace("data", input_size=[96, 96])
    with pytest.raises(CheckpointError, match=r"input_size.*\[64, 64\].*\[96, 96\]"):
        Trainer(changed, blocks_root, tmp_path / "run", resume=run.last_checkpoint)
    with pytest.raises(ConfigError, match="already holds a run.*--resume"):
        Trainer(tiny_config(max_iters=1), blocks_root, tmp_path / "run")


def test_load_for_inference_rebuilds_the_ema_model(blocks_root: Path, tmp_path: Path) -> None:
    run = train(tiny_config(max_iters=1), blocks_root, tmp_path / "run")
    model, info = load_for_inference(run.last_checkpoint)
    checkpoint = load_checkpoint(run.last_checkpoint)
    assert not model.training and info.weights == "ema" and info.input_size == (SIZE, SIZE)
    assert (info.model_name, info.radar_frames, info.num_classes, info.num_seg_classes) == ("asy-vrnet-nano", 1, 7, 9)
    assert info.revp == checkpoint.config.data.revp and info.step == 1
    for name, value in model.state_dict().items():
        assert torch.equal(value, checkpoint.ema[name])
    assert any(not torch.equal(checkpoint.ema[n], checkpoint.model[n]) for n in checkpoint.model)


def test_bad_checkpoints_are_named(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    torn = tmp_path / "torn.pt"
    torn.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"torn\.pt: not a readable torch checkpoint"):
        load_checkpoint(torn)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {}}, foreign)
    with pytest.raises(CheckpointError, match=r"foreign\.pt: missing \['ema'"):
        load_checkpoint(foreign)


def test_usv_train_train_writes_the_run_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "synth"
    assert usv_train(["synth", "--out", str(data), "--frames", "8", "--seed", "0", "--size", "128x72"]) == 0
    out = tmp_path / "run"
    arguments = ["train", "--config", "cpu-small", "--data", str(data), "--out", str(out),
                 "--img-size", "64x64", "--batch", "2", "--max-iters", "2"]
    result = subprocess.run([str(BIN / "usv-train"), *arguments], capture_output=True, text=True, timeout=600,
                            env=ONE_THREAD)
    assert result.returncode == 0, result.stderr
    assert "stopped by --max-iters after 2 steps" in result.stdout
    bars = [state for state in re.split(r"[\r\n]", result.stderr) if state.startswith("epoch 1/")]
    assert bars and re.search(r"run eta \d+:\d\d:\d\d", bars[-1]), result.stderr
    assert not any(re.search(r"\d\d:\d\d<", bar) for bar in bars), bars  # one ETA, not tqdm's for the epoch too
    for name in ("last.pt", "best.pt", "metrics.jsonl", "metrics.csv", "losses.png", "metrics.png", "config.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "losses.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (row,) = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert row["step"] == 2 and row["partial"] and math.isfinite(row["loss/total"])
    assert 0 <= row["val/drivable_miou"] <= 1 and "log_var/seg" in row
    assert load_checkpoint(out / "last.pt").config.data.input_size == (SIZE, SIZE)

    capsys.readouterr()
    assert usv_train(arguments) == 2  # the folder holds a run: refused, not overwritten
    assert "already holds a run" in capsys.readouterr().err
    bad_size = [*arguments[:6], str(tmp_path / "other"), "--img-size", "64x60"]
    assert usv_train(bad_size) == 2
    assert "multiples of 32" in capsys.readouterr().err


def test_usv_train_train_without_the_data_folder_exits_2_in_one_line(tmp_path: Path) -> None:
    result = subprocess.run([str(BIN / "usv-train"), "train", "--config", "cpu-small", "--data", str(tmp_path / "none"),
                             "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip() == f"usv-train train: error: --data {tmp_path / 'none'}: no such folder (expected a " \
                                    "WaterScenes root holding image/, radar/, calib/ ...)"
    assert not (tmp_path / "run").exists()
