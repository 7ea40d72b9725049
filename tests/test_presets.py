"""Every preset in configs/ loads into the config its name prefix names, so a mistyped key in a
shipped preset fails here rather than in a user's run."""

import dataclasses
from pathlib import Path

import pytest

from mjx_octo.config import ConfigError, load_preset
from mjx_octo.octo.presets import load_config
from train.collect_demos import CollectDemosConfig
from train.findings import FindingsConfig
from train.octo_ft import FinetuneConfig
from train.pipeline import PipelineConfig
from train.sac_brax import SacBraxArgs

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BY_PREFIX = {"sac": SacBraxArgs, "demos": CollectDemosConfig, "ft": FinetuneConfig,
             "finding": FindingsConfig, "pipeline": PipelineConfig}
PRESETS = sorted(p.stem for p in CONFIGS.glob("*.json"))


@pytest.mark.parametrize("name", PRESETS)
def test_shipped_preset_loads(name):
  prefix = name.split("_")[0]
  if prefix == "octo":
    assert "model" in load_config(name)
    return
  assert prefix in BY_PREFIX, f"configs/{name}.json: no config class for prefix {prefix!r}"
  cls = BY_PREFIX[prefix]
  cfg = load_preset(cls, name)
  if any(f.name == "preset" for f in dataclasses.fields(cls)):  # load_preset records the name
    assert cfg.preset == name
    cfg = dataclasses.replace(cfg, preset=None)
  assert cfg != cls(), f"configs/{name}.json changes nothing"


def test_unknown_preset_key_names_the_file(tmp_path):
  bad = tmp_path / "bad.json"
  bad.write_text('{"num_episodez": 3}')
  with pytest.raises(ConfigError, match=r"bad\.json.*num_episodez"):
    load_preset(PipelineConfig, str(bad))
