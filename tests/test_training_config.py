"""Training configs load through the runtime's engine (dotted paths, did-you-mean); the dict-valued
fields are typed records; checkpoints are a typed, versioned record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from edge_runtime.config import ConfigError
from edge_runtime.preprocess.revp import RevpConfig
from training.data.augment import AugmentConfig
from training.engine.checkpoint import CHECKPOINT_VERSION, Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from training.engine.config import ExperimentConfig, load_config
from training.model.config import FusionKind, ModelSwitches


@pytest.mark.parametrize("tables, message", [
    ({"model": {"switches": {"use_rimm": False}}},
     'run.toml: model.switches.use_rimm: unknown key; did you mean "use_rim"? valid keys of [model.switches]:'),
    ({"model": {"switches": {"fusion": "sum"}}}, 'run.toml: model.switches.fusion: expected one of "aff", "concat"'),
    ({"model": {"switches": {"radar_attention_stride": 3}}}, "run.toml: [model] switches: ModelConfig.radar_attention"),
    ({"data": {"augment_options": {"flip_p": 2}}}, "run.toml: data.augment_options: AugmentConfig.flip_p is a proba"),
    ({"data": {"augment_options": {"scale_range": [0.5]}}},
     "run.toml: data.augment_options.scale_range: expected a list of 2 values (a number, a number), got [0.5]"),
    ({"data": {"revp": {"floor": 0}}}, "run.toml: data.revp: RevpConfig.floor must lie in (0, 1)"),
    ({"loss": {"manual_weights": {"box": "one"}}}, 'run.toml: loss.manual_weights: expected a table of numbers, got'),
    ({"modle": {}}, 'run.toml: modle: unknown key; did you mean "model"? valid keys of the top level: model, data'),
    ({"train": {"epochs": 1.5}}, "run.toml: train.epochs: expected an integer, got 1.5"),
])
def test_mistakes_name_the_file_and_the_dotted_field(tables: dict, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        ExperimentConfig.from_dict(tables, "run.toml")
    assert message in str(error.value)


def test_the_typed_records_load_partial_tables_over_their_defaults(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('[model.switches]\nuse_rim = false\nfusion = "concat"\n[data.augment_options]\nflip_p = 0.25\n'
                    '[data.revp]\nsplat_radius = 1\n', encoding="utf-8")
    config = load_config(path)
    assert config.model.switches == ModelSwitches(use_rim=False, fusion=FusionKind.CONCAT)
    assert config.data.augment_options == AugmentConfig(flip_p=0.25)
    assert config.data.revp == RevpConfig(splat_radius=1)
    stored = json.loads(json.dumps(config.to_dict()))  # every key written, enums as their values
    assert stored["model"]["switches"]["fusion"] == "concat" and len(stored["data"]["revp"]) == 8
    assert ExperimentConfig.from_dict(stored) == config
    assert load_config("paper").model.switches == ModelSwitches()  # the bundled recipe: the paper's model


def weights_only(tmp_path: Path, config: ExperimentConfig) -> dict:
    path = tmp_path / "w.pt"
    save_checkpoint(path, Checkpoint.of_weights({"w": torch.ones(2)}, config, epoch=3, step=30))
    return torch.load(path, weights_only=True)


def test_a_checkpoint_is_a_versioned_record_that_loads_with_weights_only(tmp_path: Path) -> None:
    config = ExperimentConfig().replace("model", switches={"use_irc": False})
    data = weights_only(tmp_path, config)
    assert data["version"] == CHECKPOINT_VERSION and data["config"]["model"]["switches"]["use_irc"] is False
    loaded = load_checkpoint(tmp_path / "w.pt")
    assert loaded.config == config and (loaded.epoch, loaded.step, loaded.ema) == (3, 30, None)


def test_a_checkpoint_from_before_the_version_loads_over_the_defaults(tmp_path: Path) -> None:
    data = weights_only(tmp_path, ExperimentConfig())
    del data["version"], data["world_size"], data["running"], data["step_in_epoch"], data["ema_updates"]
    data["config"]["model"]["switches"] = {"use_rim": False}  # version 0 stored only the switches it changed
    del data["config"]["data"]["augment_options"]
    old = tmp_path / "old.pt"
    torch.save(data, old)
    loaded = load_checkpoint(old)
    assert loaded.version == CHECKPOINT_VERSION and loaded.world_size == 1 and loaded.step_in_epoch == 0
    assert loaded.config.model.switches == ModelSwitches(use_rim=False)
    assert loaded.config.data.augment_options == AugmentConfig()


def test_newer_foreign_or_bad_checkpoints_are_refused_naming_the_file(tmp_path: Path) -> None:
    data = weights_only(tmp_path, ExperimentConfig())
    for name, change, message in [
        ("newer.pt", {"version": CHECKPOINT_VERSION + 1}, r"newer\.pt: checkpoint format version 2; this usv-edge "
                                                           r"reads versions 0 to 1: .*upgrade usv-edge"),
        ("extra.pt", {"optimiser": {}}, r"extra\.pt: unknown key\(s\) \['optimiser'\] in a version 1 checkpoint"),
        ("config.pt", {"config": {"train": {"batch": "16"}}}, r"config\.pt \(config\): train\.batch: expected an "
                                                              r"integer"),
    ]:
        torch.save({**data, **change}, tmp_path / name)
        with pytest.raises(CheckpointError, match=message):
            load_checkpoint(tmp_path / name)
