"""The space of farms: styled farms are valid datasets, and the held-out families stay out of training."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from nqr_train import train
from nqr_train.dataset import DatasetError, Farm
from nqr_train.sim import config, farm, raft, style

ROOT = Path(__file__).resolve().parents[2]


def test_training_presets_show_no_held_out_family_and_held_out_presets_do():
    assert style.held_out_seen(config.preset("wild")) == []
    assert sorted(style.held_out_seen(config.preset("heldout"))) == sorted(
        f"{a}={f}" for a, f in style.HELD_OUT.items()
    )
    for axis, fam in style.HELD_OUT.items():
        assert style.held_out_seen(config.preset(f"heldout-{axis}")) == [f"{axis}={fam}"]
    # The classic look grows red-leaf lettuce: a paper farm is no zero-shot training farm.
    assert style.held_out_seen(config.preset("paper")) == ["crops=red"]


def test_the_wild_config_trains_on_wild_farms_only_and_promises_it():
    cfg = yaml.safe_load((ROOT / "python-train" / "configs" / "wild.yaml").read_text())
    assert cfg["data"]["held_out"] is True
    for spec in cfg["data"]["train"]:
        c = config.preset(spec["preset"], growers=spec["growers"], seed=spec["seed"])
        assert style.held_out_seen(c) == [], spec


def test_unknown_style_families_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown family 'neon'"):
        config.preset("paper", style={"walls": ["neon"]})
    with pytest.raises(ValueError, match="style axis 'colour'"):
        config.preset("paper", style={"colour": ["white"]})


@pytest.fixture(scope="module")
def styled_farms(tmp_path_factory):
    root = tmp_path_factory.mktemp("styled")
    out = {}
    for name, seed in (("wild", 5), ("heldout", 6)):
        cfg = config.preset(name, growers=3, seed=seed, captures=1, seeders=2)
        farm.generate(cfg, root / name, workers=2, progress=False)
        out[name] = (cfg, root / name)
    return out


def test_a_styled_farm_is_a_dataset_whose_labels_lie_in_its_images(styled_farms):
    for _, d in styled_farms.values():
        f = Farm.open(d)
        meta = json.loads((d / "farm.json").read_text())
        for cap in meta["captures"]:
            assert (d / cap["image"]).exists(), cap["image"]
        for lab in f.growing_labels():
            w, h = f.camera(lab["robot"])["width"], f.camera(lab["robot"])["height"]
            for r in lab["rafts"]:
                v = np.array(r["vertices"])
                assert (v[:, 0] > 0).all() and (v[:, 0] < w).all() and (v[:, 1] > 0).all() and (v[:, 1] < h).all()


def test_held_out_layout_lays_rafts_lengthwise(styled_farms):
    for name, want in (("wild", np.pi / 2), ("heldout", 0.0)):
        cfg, _ = styled_farms[name]
        p = farm.plan(cfg)
        for g in range(cfg.growers):
            for pose in farm.bench_poses(cfg, p, g):
                angle = np.arctan2(pose[1, 0], pose[0, 0]) % np.pi  # the raft's u axis on the bench
                assert abs(angle - want) < 0.2 or abs(angle - want - np.pi) < 0.2


def test_train_refuses_a_farm_with_a_held_out_family(styled_farms):
    train.check_held_out([styled_farms["wild"][1]])
    with pytest.raises(DatasetError, match="held-out style famil"):
        train.check_held_out([styled_farms["heldout"][1]])


def test_a_network_with_farms_of_its_own_keeps_the_held_out_promise(styled_farms, tmp_path):
    # The plant network's own farms are checked too, before anything trains.
    cfg = {"data": {"held_out": True, "train": [{"path": str(styled_farms["wild"][1])}]},
           "models": {"plants": {"data": [{"path": str(styled_farms["heldout"][1])}], "steps": 1}}}  # fmt: skip
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(DatasetError, match="held-out style famil"):
        train.main(path, tmp_path / "run", tmp_path / "farms", progress=False)
    assert not (tmp_path / "run" / "plants.pt").exists()


def test_a_raft_s_colours_are_no_identity_code():
    # Drawn per view: a raft's seeding colours say nothing of its bench colours (a real farm's
    # rafts are of one or two tray types; per-raft colours kept across views would be a code).
    cfg = config.preset("wild", seed=9)
    seed = np.array([style.raft_look(cfg, i, False).foam.mean() for i in range(300)])
    grow = np.array([style.raft_look(cfg, i, True).foam.mean() for i in range(300)])
    assert abs(np.corrcoef(seed, grow)[0, 1]) < 0.2
    assert style.raft_cfg(cfg).wall == style.raft_cfg(cfg.replace(seed=9)).wall  # one tray per farm


def test_robots_seed_draws_the_same_robots_and_tray_with_other_rafts():
    # The same farm on other days: an adaptation farm whose robots are the scored farm's.
    scored = config.preset("heldout", seed=3100)
    later = config.preset("heldout", seed=3102).replace(robots_seed=3100)
    assert later.robots == 3100 and scored.robots == 3100
    cams = [(farm.seeder_camera(later, s), farm.seeder_camera(scored, s)) for s in range(4)]
    for a, b in [*cams, (farm.grower_camera(later, 7), farm.grower_camera(scored, 7))]:
        assert (a.width, a.height) == (b.width, b.height)
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.rvec, b.rvec)
    assert style.raft_cfg(later) == style.raft_cfg(scored).replace(seed=3102, robots_seed=3100)
    assert style.layout(later) == style.layout(scored)
    plant = config.PLANT_TYPES[0]
    a, b = raft.make_raft(scored, 0, plant), raft.make_raft(later, 0, plant)
    assert len(a.seeds_uv) != len(b.seeds_uv) or not np.allclose(a.seeds_uv, b.seeds_uv)
