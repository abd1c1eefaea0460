"""Validation and test instances (issue 16, item 3) and the bigger collection's shape families (item 4): the
collection's roles, the defaults' byte-identical output, the benchmark's split handling, spread over instances and the
default-choosing score; on the tiny trained collection, ``choose-default`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_triplane_pipeline import prior_path, run  # noqa: F401  (the tiny trained collection: module fixtures)

from prob3d_plugins.scenes.errors import SceneError
from prob3d_plugins.scenes.generate import CollectionOptions
from prob3d_plugins.scripts.make_scene import main as make_scene
from prob3d_plugins.triplane import benchmarking as bench
from prob3d_plugins.triplane.benchmarking import BenchmarkError
from prob3d_plugins.triplane.splits import SplitError, check_scenes_in_split, heldout_instances

REPO = Path(__file__).resolve().parents[1]
TINY = ["--num-train", "1", "--num-eval", "1", "--resolution", "16", "--no-progress"]


@pytest.fixture(scope="module")
def families(tmp_path_factory) -> Path:
    """12 instances of the primitive and composed families, 4 held out of which 2 are validation instances."""
    out = tmp_path_factory.mktemp("families") / "col"
    args = ["collection", "--output-dir", str(out), "--num-instances", "12", "--num-heldout", "4"]
    assert make_scene([*args, "--num-validation", "2", "--families", "primitive", "composed", *TINY]) == 0
    return out


def test_validation_and_test_roles_and_the_shape_families(families):
    entries = json.loads((families / "collection.json").read_text())["instances"]
    assert [e["split"] for e in entries] == ["train"] * 8 + ["heldout"] * 4
    assert [e.get("role") for e in entries] == [None] * 8 + ["validation"] * 2 + ["test"] * 2
    assert {e["family"] for e in entries} == {"primitive", "composed"}
    composed = [e for e in entries if e["family"] == "composed"]
    assert composed and all(2 <= len(e["mesh"].split("+")) <= 3 for e in composed)
    assert heldout_instances(families, "validation") == ["instance_00008", "instance_00009"]
    assert heldout_instances(families, "test") == ["instance_00010", "instance_00011"]
    assert len(heldout_instances(families, "heldout")) == 4
    assert check_scenes_in_split(families, ["9"], "validation") == ["instance_00009"]
    with pytest.raises(SplitError, match="not a validation instance"):
        check_scenes_in_split(families, ["instance_00010"], "validation")
    with pytest.raises(SplitError, match="not a test instance"):
        check_scenes_in_split(families, ["instance_00000"], "test")  # a training instance


def test_a_family_stratified_split_balances_validation_and_test_and_keeps_the_training_instances(tmp_path):
    """--stratify-heldout: validation and test each hold every family once (6 held out, 3 validation, 3 families);
    the training instances' files are byte-identical to those of the same collection drawn without it."""
    args = ["collection", "--num-instances", "10", "--num-heldout", "6", "--num-validation", "3", *TINY]
    args += ["--families", "mesh", "primitive", "composed", "--meshes", "bunny"]
    assert make_scene([*args, "--output-dir", str(tmp_path / "drawn")]) == 0
    assert make_scene([*args, "--output-dir", str(tmp_path / "strat"), "--stratify-heldout"]) == 0
    entries = json.loads((tmp_path / "strat" / "collection.json").read_text())["instances"]
    roles = [(e.get("role"), e["family"]) for e in entries[4:]]
    families = ["mesh", "primitive", "composed"]
    assert roles == [("validation", f) for f in families] + [("test", f) for f in families]
    drawn = json.loads((tmp_path / "drawn" / "collection.json").read_text())["instances"]
    assert entries[:4] == drawn[:4]
    for k in range(4):
        for name in ("transforms_train.json", "train/frame_train_00000.png"):
            a = (tmp_path / "drawn" / f"instance_{k:05d}" / name).read_bytes()
            assert a == (tmp_path / "strat" / f"instance_{k:05d}" / name).read_bytes()
    with pytest.raises(SceneError, match="--stratify-heldout needs --families and --num-validation"):
        CollectionOptions(num_instances=10, num_heldout=4, stratify_heldout=True).validate()


def test_a_heldout_seed_gives_new_heldout_instances_and_the_same_training_ones(tmp_path):
    """--heldout-seed (a fresh test split, issue 32 item 5): the training instances are byte-identical to the
    collection's without it, so a model trained there applies; the held-out ones are new, with the same roles and
    stratified families."""
    args = ["collection", "--num-instances", "10", "--num-heldout", "6", "--num-validation", "3", *TINY]
    args += ["--families", "mesh", "primitive", "composed", "--meshes", "bunny", "--stratify-heldout"]
    assert make_scene([*args, "--output-dir", str(tmp_path / "old")]) == 0
    assert make_scene([*args, "--output-dir", str(tmp_path / "new"), "--heldout-seed", "1"]) == 0
    old = json.loads((tmp_path / "old" / "collection.json").read_text())["instances"]
    new = json.loads((tmp_path / "new" / "collection.json").read_text())["instances"]
    assert old[:4] == new[:4]
    for k in range(4):
        for name in ("transforms_train.json", "train/frame_train_00000.png"):
            a = (tmp_path / "old" / f"instance_{k:05d}" / name).read_bytes()
            assert a == (tmp_path / "new" / f"instance_{k:05d}" / name).read_bytes()
    assert [(e.get("role"), e["family"]) for e in new[4:]] == [(e.get("role"), e["family"]) for e in old[4:]]
    assert all(a != b for a, b in zip(old[4:], new[4:], strict=True))  # every held-out instance is another object
    for k in range(4, 10):
        a = (tmp_path / "old" / f"instance_{k:05d}" / "train/frame_train_00000.png").read_bytes()
        assert a != (tmp_path / "new" / f"instance_{k:05d}" / "train/frame_train_00000.png").read_bytes()
    manifest = json.loads((tmp_path / "new" / "prob3d_scene.json").read_text())
    assert manifest["params"]["heldout_seed"] == 1
    assert "heldout_seed" not in json.loads((tmp_path / "old" / "prob3d_scene.json").read_text())["params"]
    # the benchmark's --heldout-collection takes the new one for a run trained on the old one, and no other
    from dataclasses import dataclass

    from prob3d_plugins.triplane.benchmarking import BenchmarkError, with_heldout_collection

    @dataclass
    class Run:
        collection: Path

    assert with_heldout_collection(Run(tmp_path / "old"), tmp_path / "new").collection == tmp_path / "new"
    assert make_scene([*args, "--output-dir", str(tmp_path / "other"), "--seed", "2"]) == 0
    with pytest.raises(BenchmarkError, match="its training instances are not those"):
        with_heldout_collection(Run(tmp_path / "old"), tmp_path / "other")


def test_every_shape_fits_the_collection_box_and_is_seen(families):
    """Objects of every family stand inside SCENE_BOUND (the auto-decoder's box) and cover part of every image."""
    import imageio.v3 as iio

    from prob3d_plugins.common.constants import COLLECTION_HEIGHT_RANGE, SCENE_BOUND
    from prob3d_plugins.scenes import kinds

    rng = np.random.default_rng(5)
    for family in ("primitive", "composed"):
        for _ in range(20):
            height = float(rng.uniform(*COLLECTION_HEIGHT_RANGE))
            yaw = float(rng.uniform(0, 2 * np.pi))
            state = rng.bit_generator.state
            for angle, check in ((0.0, "extent"), (yaw, "bound")):
                rng.bit_generator.state = state  # the same shape, unturned and turned
                objects, _ = kinds.family_objects(family, rng, height, yaw=angle)
                points = np.concatenate([o.mesh.vertices @ o.pose[:3, :3].T + o.pose[:3, 3] for o in objects])
                if check == "extent":  # normalised like the meshes: the largest extent is the height
                    assert float((points.max(0) - points.min(0)).max()) == pytest.approx(height, rel=1e-6)
                    assert np.allclose(points.max(0) + points.min(0), 0.0, atol=1e-6)  # centred on the origin
                else:
                    assert float(np.abs(points).max()) < SCENE_BOUND
    for folder in sorted(families.glob("instance_*")):
        alpha = iio.imread(next((folder / "train").glob("*.png")))[..., 3]
        assert (alpha > 0).mean() > 0.02


def test_default_collection_is_unchanged_by_the_new_options(tmp_path):
    """Without --families / --num-validation the manifest and collection.json carry no trace of them (so the files
    are byte-identical to those made before the options existed), and bad values fail with one-line errors."""
    manifest = CollectionOptions().manifest()
    assert "families" not in manifest["params"] and "num_validation" not in manifest["params"]
    assert "num_validation" in CollectionOptions(num_validation=1).manifest()["params"]
    out = tmp_path / "col"
    assert (
        make_scene(["collection", "--output-dir", str(out), "--num-instances", "2", "--num-heldout", "1", *TINY]) == 0
    )
    entries = json.loads((out / "collection.json").read_text())["instances"]
    assert all(set(e) == {"path", "instance", "mesh", "height", "color", "split"} for e in entries)
    with pytest.raises(SplitError, match="no validation/test roles"):
        heldout_instances(out, "test")
    assert heldout_instances(out, "heldout") == ["instance_00001"]
    with pytest.raises(SceneError, match="--num-validation"):
        CollectionOptions(num_heldout=1, num_validation=2).validate()
    with pytest.raises(SceneError, match="--families"):
        CollectionOptions(families=("blob",)).validate()


def test_benchmark_spread_candidates_and_score():
    rows = [{"scene": "a", "x": 1.0, "y": float("nan")}, {"scene": "b", "x": 3.0, "y": 2.0}]
    summary = bench.summarise(rows)
    assert summary["mean"]["x"] == 2.0 and summary["std"]["x"] == pytest.approx(np.sqrt(2.0))
    assert (summary["min"]["x"], summary["max"]["x"]) == (1.0, 3.0)
    assert summary["mean"]["y"] == 2.0 and summary["std"]["y"] == 0.0  # one finite value: no spread
    assert bench.parse_candidate("tweedie:T=4") == ("tweedie", 4.0, None)
    assert bench.parse_candidate("guided") == ("guided", 1.0, None)
    assert bench.parse_candidate("dps:noise=opacity-plugin") == ("dps", 1.0, "opacity-plugin")
    assert bench.parse_candidate("smc:T=2,noise=channel") == ("smc", 2.0, "channel")
    bad_ones = (("annealed", "unknown sampler"), ("tweedie:T=0", "positive"), ("tweedie:x=1", "T="))
    bad_ones += (("dps:noise=pixel", "noise must be one of"),)
    for bad, message in bad_ones:
        with pytest.raises(BenchmarkError, match=message):
            bench.parse_candidate(bad)
    assert bench.coverage_error({"fg_coverage50": 0.5, "fg_coverage90": 0.9}) == 0.0
    assert bench.coverage_error({"fg_coverage50": 0.3, "fg_coverage90": 1.0}) == pytest.approx(0.3)
    assert (
        bench.Benchmark(Path("c"), Path("p")).num_samples >= 16
        and bench.Benchmark(Path("c"), Path("p")).split == "test"
    )
    with pytest.raises(BenchmarkError, match="never on --split test"):
        bench.choose_default(bench.ChooseDefault(Path("c"), Path("p"), split="test"))


def test_choose_default_and_benchmark_on_the_tiny_collection(run, prior_path, tmp_path):  # noqa: F811
    """The tiny collection has no roles: its held-out instance is usable only as ``heldout``, and the table says that
    it is not a test result; choose-default ranks every candidate by the object coverage error."""
    args = bench.ChooseDefault(
        run["config"],
        prior_path,
        split="heldout",
        decoder_noise=False,  # the specs' fixed sigma: the plain candidate is the grid's 0.05
        candidates=("guided", "tweedie:T=4"),
        levels=("views:k=1",),
        num_samples=2,
        steps=2,
        rays_per_step=64,
        out=tmp_path / "choice.json",
        markdown=tmp_path / "choice.md",
        predictive_noise_grid=(0.05, 0.3),
        predictive_dof_grid=(3.0,),
        predictive_gain_grid=(2.0,),
        depth_noise_grid=(0.02, 0.2),
        predictive_residual_grid=(),
        save_samples=tmp_path / "samples",
    )
    doc = bench.choose_default(args)
    names = {"guided", "tweedie:T=4"}
    grid = {f"@noise={s}{d}{g}" for s in ("0.05", "0.3") for d in ("", ",dof=3") for g in ("", ",gain=2")}
    assert set(doc["ranking"]) == names | {c + g for c in names for g in grid}
    assert doc["candidates"]["guided@noise=0.3,dof=3"]["predictive_dof"] == 3.0
    # the depth noise is ranked on the chosen sampler's samples, one entry per depth noise and kernel
    assert doc["candidates"]["guided@noise=0.05,gain=2"]["predictive_std_gain"] == 2.0
    assert len(doc["depth_ranking"]) == 8 and doc["chosen"]["depth_predictive_noise"] in (0.02, 0.2)
    assert doc["depth_candidates"][doc["depth_ranking"][0]]["sampler"] == doc["chosen"]["sampler"]
    # rescoring the saved samples with the same grids gives back the same ranking and errors; another grid differs
    same = bench.rescore(
        bench.Rescore(
            args.out,
            tmp_path / "samples",
            out=tmp_path / "again.json",
            markdown=tmp_path / "again.md",
            predictive_noise=None,
            predictive_noise_grid=(0.05, 0.3),
            predictive_dof_grid=(3.0,),
            predictive_gain_grid=(2.0,),
            depth_noise_grid=(0.02, 0.2),
        )
    )
    assert same["ranking"] == doc["ranking"] and same["chosen"] == doc["chosen"]
    for name in doc["ranking"]:
        assert same["candidates"][name]["coverage_error"] == pytest.approx(doc["candidates"][name]["coverage_error"])
    other = bench.rescore(
        bench.Rescore(
            args.out, tmp_path / "samples", out=tmp_path / "other.json", predictive_noise_grid=(0.01,), compact=True
        )
    )
    kept = json.loads((tmp_path / "other.json").read_text())["candidates"]["guided"]["levels"]["views:k=1"]
    assert "fg_pred_coverage50" in kept["mean"] and not any("_s0.01" in k for k in kept["per_scene"][0])
    assert set(other["ranking"]) == names | {f"{c}@noise=0.01" for c in names} and not other["depth_ranking"]
    # merging the same rows filed under another instance name doubles the rows and leaves every mean as it was
    import shutil

    twin = json.loads(args.out.read_text())
    (scene,) = twin["scenes"]
    twin["scenes"] = ["twin"]
    for text, c in twin["candidates"].items():
        for level, data in c["levels"].items():
            for row in data.get("per_scene", []):
                row["scene"] = "twin"
                saved = bench.sample_file(tmp_path / "samples" / text, level, scene)
                shutil.copy(saved, saved.with_name("twin.pt"))
    (tmp_path / "twin.json").write_text(json.dumps(twin))
    merged = bench.rescore(
        bench.Rescore(
            args.out,
            tmp_path / "samples",
            out=tmp_path / "merged.json",
            predictive_noise=None,
            predictive_noise_grid=(0.05, 0.3),
            merge=(tmp_path / "twin.json",),
        )
    )
    assert merged["scenes"] == [scene, "twin"]
    assert len(merged["candidates"]["guided"]["levels"]["views:k=1"]["per_scene"]) == 2
    for name in merged["ranking"]:
        assert merged["candidates"][name]["coverage_error"] == pytest.approx(doc["candidates"][name]["coverage_error"])
    # --keep-scores merges and ranks again with the files' own grids, reading no samples (rows scored with the
    # opacity-dependent noise, which rescore cannot rebuild)
    kept_merge = bench.rescore(
        bench.Rescore(
            args.out,
            tmp_path / "nothing",
            out=tmp_path / "kept_merge.json",
            merge=(tmp_path / "twin.json",),
            keep_scores=True,
        )
    )
    assert kept_merge["ranking"] == doc["ranking"] and kept_merge["chosen"] == doc["chosen"]
    assert len(kept_merge["candidates"]["guided"]["levels"]["views:k=1"]["per_scene"]) == 2
    for name in doc["ranking"]:
        assert kept_merge["candidates"][name]["coverage_error"] == pytest.approx(
            doc["candidates"][name]["coverage_error"]
        )
    # one file per candidate on the same instances joins into the same ranking
    for keep in names:
        part = json.loads(args.out.read_text())
        part["candidates"] = {k: v for k, v in part["candidates"].items() if k.split("@")[0] == keep}
        (tmp_path / f"part_{keep}.json").write_text(json.dumps(part))
    joined = bench.rescore(
        bench.Rescore(
            tmp_path / "part_guided.json",
            tmp_path / "samples",
            out=tmp_path / "joined.json",
            predictive_noise=None,
            predictive_noise_grid=(0.05, 0.3),
            merge=(tmp_path / "part_tweedie:T=4.json",),
        )
    )
    assert set(joined["ranking"]) == set(merged["ranking"]) and joined["scenes"] == [scene]
    for name in joined["ranking"]:
        assert joined["candidates"][name]["coverage_error"] == pytest.approx(
            merged["candidates"][name]["coverage_error"]
        )
    with pytest.raises(BenchmarkError, match="repeats candidates"):
        bench.rescore(
            bench.Rescore(
                tmp_path / "part_guided.json", tmp_path / "samples", out=tmp_path / "m.json", merge=(args.out,)
            )
        )
    with pytest.raises(BenchmarkError, match="repeats instances"):
        bench.rescore(
            bench.Rescore(
                tmp_path / "twin.json", tmp_path / "samples", out=tmp_path / "m.json", merge=(tmp_path / "merged.json",)
            )
        )
    with pytest.raises(BenchmarkError, match="no saved samples"):
        bench.rescore(bench.Rescore(args.out, tmp_path / "nothing", out=tmp_path / "x.json"))
    assert doc["split"] == "heldout"
    # the predictive at the likelihood's own sigma (0.05, views' default) is the plain candidate's score
    for c in names:
        assert doc["candidates"][f"{c}@noise=0.05"]["coverage_error"] == pytest.approx(
            doc["candidates"][c]["coverage_error"]
        )
        assert doc["candidates"][f"{c}@noise=0.3"]["predictive_noise"] == 0.3
    errors = [doc["candidates"][c]["coverage_error"] for c in doc["ranking"]]
    assert errors == sorted(errors) and all(0.0 <= e <= 1.4 for e in errors)
    assert doc["chosen"]["sampler"] == doc["candidates"][doc["ranking"][0]]["sampler"]
    assert "not a test result" in (tmp_path / "choice.md").read_text()
    with pytest.raises(SplitError, match="no validation/test roles"):
        bench.main(bench.Benchmark(run["config"], prior_path, num_samples=2, steps=2, out=tmp_path / "t.json"))
    # a benchmark file rescored at its own noise keeps every score; at another noise only the predictive ones move
    table = bench.main(
        bench.Benchmark(
            run["config"],
            prior_path,
            split="heldout",
            levels=("views:k=1",),
            num_samples=2,
            steps=2,
            rays_per_step=64,
            baselines=(),
            noise_model="channel",  # one std per channel: what rescore rebuilds
            out=tmp_path / "h.json",
            save_samples=tmp_path / "hs",
        )
    )
    row = table["levels"]["views:k=1"]["per_scene"][0]
    again = bench.rescore(bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "h2.json"))
    row2 = again["levels"]["views:k=1"]["per_scene"][0]
    moved = [k for k, v in row.items() if k != "scene" and row2.get(k) != pytest.approx(v, nan_ok=True)]
    assert not moved
    wider = bench.rescore(
        bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "h3.json", predictive_noise=2.0)
    )
    row3 = wider["levels"]["views:k=1"]["per_scene"][0]
    assert row3["psnr_mean"] == row["psnr_mean"] and row3["fg_pred_coverage50"] > row["fg_pred_coverage50"]
    assert (tmp_path / "h3.png").is_file()
    # --keep-existing keeps a rescored file's levels only under the same noise, and says which levels were rescored
    assert table["predictive"]["predictive_noise"] == bench.Benchmark(Path("c"), Path("p")).predictive_noise
    shutil.copy(tmp_path / "h3.json", tmp_path / "k.json")
    kept_args = dict(split="heldout", levels=("views:k=1",), num_samples=2, steps=2, rays_per_step=64, baselines=())
    kept_args.update(noise_model="channel")
    kept_args.update(out=tmp_path / "k.json", markdown=tmp_path / "k.md", keep_existing=True)
    with pytest.raises(BenchmarkError, match="scored with other predictive noise"):
        bench.main(bench.Benchmark(run["config"], prior_path, **kept_args))
    continued = bench.main(bench.Benchmark(run["config"], prior_path, predictive_noise=2.0, **kept_args))
    assert json.dumps(continued["levels"]["views:k=1"]["per_scene"][0]) == json.dumps(row3)  # kept as it was
    assert "rescored" not in continued
    assert continued["rescored_levels"][0]["levels"] == ["views:k=1"]
    assert continued["rescored_levels"][0]["predictive_noise"] == 2.0
    assert "Levels views:k=1: predictive scores recomputed" in (tmp_path / "k.md").read_text()
    assert "as the run wrote them" not in (tmp_path / "k.md").read_text()  # no level was scored by the run
    # a level in the file that this run does not ask for is kept, not dropped (no sampling: views:k=1 is done)
    extra = json.loads((tmp_path / "k.json").read_text())
    extra["levels"] = {"views:k=3": extra["levels"]["views:k=1"], **extra["levels"]}
    (tmp_path / "k.json").write_text(json.dumps(extra))
    kept = bench.main(bench.Benchmark(run["config"], prior_path, predictive_noise=2.0, **kept_args))
    assert list(kept["levels"]) == ["views:k=1", "views:k=3"]  # in the table's order
    assert list(json.loads((tmp_path / "k.json").read_text())["levels"]) == ["views:k=1", "views:k=3"]
    saved = torch.load(bench.sample_file(tmp_path / "hs", "views:k=1", row["scene"]), weights_only=True)
    assert saved["latents"].shape[0] == 2 and saved["rgb"].shape[0] == 2
    # a benchmark file on other instances merges into the table; a choose-default file or other sizes do not
    twin = json.loads((tmp_path / "h.json").read_text())
    twin["scenes"] = ["twin"]
    twin["levels"]["views:k=1"]["per_scene"][0]["scene"] = "twin"
    saved_path = bench.sample_file(tmp_path / "hs", "views:k=1", row["scene"])
    shutil.copy(saved_path, saved_path.with_name("twin.pt"))
    (tmp_path / "h_twin.json").write_text(json.dumps(twin))
    both = bench.rescore(
        bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "h4.json", merge=(tmp_path / "h_twin.json",))
    )
    assert both["scenes"] == [row["scene"], "twin"]
    level = both["levels"]["views:k=1"]
    assert [r["scene"] for r in level["per_scene"]] == [row["scene"], "twin"]
    assert level["mean"]["fg_pred_coverage50"] == pytest.approx(row2["fg_pred_coverage50"])
    assert level["std"]["fg_pred_coverage50"] == pytest.approx(0.0, abs=1e-12)
    # another level of the same instances, merged into a file of a later level, comes first (the table's order)
    later = json.loads((tmp_path / "h.json").read_text())
    later["levels"] = {"views:k=3": later["levels"]["views:k=1"]}
    (tmp_path / "h_later.json").write_text(json.dumps(later))
    ordered = bench.rescore(
        bench.Rescore(
            tmp_path / "h_later.json",
            tmp_path / "hs",
            out=tmp_path / "h5.json",
            merge=(tmp_path / "h.json",),
            keep_scores=True,
        )
    )
    assert list(ordered["levels"]) == ["views:k=1", "views:k=3"]
    assert list(json.loads((tmp_path / "h5.json").read_text())["levels"]) == ["views:k=1", "views:k=3"]
    # another run's baseline columns (same level and instance) replace the row's; the prior's predictive scores do not
    source = json.loads((tmp_path / "h.json").read_text())
    source["levels"]["views:k=1"]["per_scene"][0].update(
        {"max-likelihood": 12.5, "nerf_ssim": 0.25, "prior_fg_coverage50": 0.4, "prior_fg_pred_coverage50": 0.3}
    )
    (tmp_path / "h_base.json").write_text(json.dumps(source))
    based = bench.rescore(
        bench.Rescore(
            tmp_path / "h.json",
            tmp_path / "hs",
            out=tmp_path / "h6.json",
            markdown=tmp_path / "h6.md",
            baselines_from=(tmp_path / "h_base.json",),
        )
    )
    row6 = based["levels"]["views:k=1"]["per_scene"][0]
    assert (row6["max-likelihood"], row6["nerf_ssim"], row6["prior_fg_coverage50"]) == (12.5, 0.25, 0.4)
    assert "prior_fg_pred_coverage50" not in row6 and row6["psnr_mean"] == row["psnr_mean"]
    assert "Baseline columns" in (tmp_path / "h6.md").read_text()
    source["levels"]["views:k=1"]["per_scene"][0]["scene"] = "elsewhere"
    (tmp_path / "h_base.json").write_text(json.dumps(source))
    with pytest.raises(BenchmarkError, match="no row for views:k=1"):
        bench.rescore(
            bench.Rescore(
                tmp_path / "h.json",
                tmp_path / "hs",
                out=tmp_path / "x.json",
                baselines_from=(tmp_path / "h_base.json",),
            )
        )
    # the same instance at another level joins the table as a level
    other_level = json.loads((tmp_path / "h.json").read_text())
    other_level["levels"] = {"views:k=2": other_level["levels"].pop("views:k=1")}
    (tmp_path / "h_level.json").write_text(json.dumps(other_level))
    shutil.copytree(tmp_path / "hs" / "views:k=1", tmp_path / "hs" / "views:k=2")
    levels = bench.rescore(
        bench.Rescore(
            tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "h5.json", merge=(tmp_path / "h_level.json",)
        )
    )
    assert list(levels["levels"]) == ["views:k=1", "views:k=2"] and levels["scenes"] == [row["scene"]]
    # --keep-scores joins levels without reading samples: the rows keep their scores, the table says nothing of noise
    source["levels"]["views:k=1"]["per_scene"][0]["scene"] = row["scene"]
    (tmp_path / "h_base.json").write_text(json.dumps(source))
    other_level["levels"]["views:k=2"]["per_scene"][0]["fg_pred_coverage50"] = 0.125
    (tmp_path / "h_level.json").write_text(json.dumps(other_level))
    kept = bench.rescore(
        bench.Rescore(
            tmp_path / "h.json",
            tmp_path / "no_samples",
            out=tmp_path / "h7.json",
            markdown=tmp_path / "h7.md",
            merge=(tmp_path / "h_level.json",),
            baselines_from=(tmp_path / "h_base.json", tmp_path / "h_level.json"),
            keep_scores=True,
        )
    )
    assert kept["levels"]["views:k=2"]["per_scene"][0]["fg_pred_coverage50"] == 0.125
    assert kept["levels"]["views:k=2"]["mean"]["fg_pred_coverage50"] == 0.125
    assert kept["levels"]["views:k=1"]["per_scene"][0]["max-likelihood"] == 12.5 and "rescored" not in kept
    assert "recomputed" not in (tmp_path / "h7.md").read_text()
    # an input's earlier rescoring record is kept for the levels it covers, not for the joined file
    rescored = json.loads((tmp_path / "h.json").read_text())
    rescored["rescored"] = {"samples": "hs", "predictive_noise": 0.3, "predictive_dof": 3.0}
    (tmp_path / "h_rescored.json").write_text(json.dumps(rescored))
    joined = bench.rescore(
        bench.Rescore(
            tmp_path / "h_rescored.json",
            tmp_path / "no_samples",
            out=tmp_path / "h8.json",
            markdown=tmp_path / "h8.md",
            merge=(tmp_path / "h_level.json",),
            keep_scores=True,
        )
    )
    assert "rescored" not in joined and joined["rescored_levels"] == [
        {"samples": "hs", "predictive_noise": 0.3, "predictive_dof": 3.0, "levels": ["views:k=1"]}
    ]
    assert "Levels views:k=1: predictive scores recomputed" in (tmp_path / "h8.md").read_text()
    assert "The other levels' predictive scores as the run wrote them" in (tmp_path / "h8.md").read_text()
    again = bench.rescore(
        bench.Rescore(tmp_path / "h8.json", tmp_path / "no_samples", out=tmp_path / "h9.json", keep_scores=True)
    )
    assert again["rescored_levels"] == joined["rescored_levels"]  # a joined file's records carry over as they are
    with pytest.raises(BenchmarkError, match="repeats levels"):
        bench.rescore(
            bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "x.json", merge=(tmp_path / "h.json",))
        )
    with pytest.raises(BenchmarkError, match="is a choose-default file"):
        bench.rescore(bench.Rescore(tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "x.json", merge=(args.out,)))
    twin["num_samples"] = 3
    (tmp_path / "h_twin.json").write_text(json.dumps(twin))
    with pytest.raises(BenchmarkError, match="differs from .* in its num_samples"):
        bench.rescore(
            bench.Rescore(
                tmp_path / "h.json", tmp_path / "hs", out=tmp_path / "x.json", merge=(tmp_path / "h_twin.json",)
            )
        )


CHOICE_FILE = REPO / "benchmarks/results/triplane_col112s_choose_default_t1_2026-12-25.json"
"""The committed validation choice the defaults come from."""
KERNEL_CHOICE_FILE = REPO / "benchmarks/results/triplane_col112s_choose_default_3samplers_2026-12-17.json"
"""The earlier choice the fitted predictive kernel (an option now) comes from."""


def test_the_defaults_are_the_validation_choice():
    """prob3d-posterior, the library settings and the benchmark share one default, the one the committed
    choose-default run on the validation instances picked: sampler, temperature and likelihood noise model, with the
    predictive the samples plus the likelihood's own noise (issue 32: no kernel fitted for coverage). The fitted
    kernel's constants are the earlier choice's."""
    from prob3d_plugins.scripts.posterior import Posterior
    from prob3d_plugins.triplane import samplers as S
    from prob3d_plugins.triplane.posterior_run import PosteriorSettings

    choice = json.loads(CHOICE_FILE.read_text())
    assert choice["split"] == "validation" and choice["num_samples"] >= 16 and "fg_pred_" in choice["score"]
    assert len(choice["scenes"]) == 6  # every validation instance of the collection
    assert len(choice["levels"]) == len(bench.DEFAULT_LEVELS)  # chosen at every level the test table reports
    assert not any(choice[k] for k in ("noise_grid", "dof_grid", "gain_grid", "depth_noise_grid", "residual_grid"))
    assert len(choice["ranking"]) >= 3 and all("@" not in name for name in choice["ranking"])  # samplers only
    likelihood_noise = (None, None, 0.0, None, None, None, 0.0)
    keys = ("predictive_noise", "predictive_dof", "predictive_std_gain", "predictive_residual_scale")
    keys += ("depth_predictive_noise", "depth_predictive_dof", "depth_predictive_std_gain")
    chosen = choice["chosen"]
    assert (chosen["sampler"], chosen["temperature"], chosen["noise_model"]) == (
        S.DEFAULT_SAMPLER,
        S.DEFAULT_TEMPERATURE,
        S.DEFAULT_NOISE_MODEL,
    )
    assert tuple(chosen[k] for k in keys) == likelihood_noise
    assert S.DEFAULT_SAMPLER in S.TEMPERATURE_ONE_SAMPLERS and S.DEFAULT_TEMPERATURE == 1.0
    kernel = json.loads(KERNEL_CHOICE_FILE.read_text())["chosen"]
    assert tuple(kernel[k] for k in keys) == (
        S.KERNEL_PREDICTIVE_NOISE,
        S.KERNEL_PREDICTIVE_DOF,
        S.KERNEL_PREDICTIVE_STD_GAIN,
        S.KERNEL_PREDICTIVE_RESIDUAL_SCALE,
        S.KERNEL_DEPTH_PREDICTIVE_NOISE,
        S.KERNEL_DEPTH_PREDICTIVE_DOF,
        S.KERNEL_DEPTH_PREDICTIVE_STD_GAIN,
    )
    defaults = (S.DEFAULT_SAMPLER, S.DEFAULT_TEMPERATURE, S.DEFAULT_NOISE_MODEL) + likelihood_noise
    st = PosteriorSettings()
    got = (st.sampler, st.guidance.temperature, st.noise_model) + tuple(getattr(st, k) for k in keys)
    assert got == defaults
    for args in (Posterior(Path("c"), Path("p"), "1").posterior, bench.Benchmark(Path("c"), Path("p"))):
        assert (args.sampler, args.temperature, args.noise_model) + tuple(getattr(args, k) for k in keys) == defaults
    # the options reach the settings the sampling and scoring run with, under the same flags in both commands
    import tyro

    flags = ["--predictive-dof", "3", "--depth-predictive-noise", "0.05", "--predictive-residual-scale", "None"]
    cli = tyro.cli(Posterior, args=["--load-config", "c", "--prior", "p", "--scene", "1", *flags])
    benchmark = tyro.cli(bench.Benchmark, args=["c", "p", *flags])
    for st in (cli.posterior, PosteriorSettings.of(benchmark)):
        assert type(st) is PosteriorSettings
        assert (st.predictive_dof, st.depth_predictive_noise, st.predictive_residual_scale) == (3.0, 0.05, None)
    assert PosteriorSettings.of(benchmark).num_samples == 16  # the benchmark's own default


def test_the_choice_markdown_reports_each_samplers_own_diagnostics():
    """The ranking's markdown ends with the plain candidates' own and predictive coverage and the chains'
    diagnostics (MALA acceptance, SMC effective sample size, trust-region binds); a grid entry and a column no
    sampler reports are left out."""
    level = "views:k=1"

    def cand(**mean):
        return {
            "coverage_error": 0.1,
            "coverage_error_std": 0.0,
            "worst_level_coverage_error": 0.1,
            "psnr_mean": 20.0,
            "seconds_per_sample": 1.0,
            "levels": {
                level: {
                    "mean": {
                        "fg_coverage50": 0.4,
                        "fg_coverage90": 0.8,
                        "fg_pred_coverage50": 0.45,
                        "fg_pred_coverage90": 0.85,
                        **mean,
                    }
                }
            },
        }

    doc = {
        "levels": [level],
        "score": "fg_",
        "split": "validation",
        "scenes": ["a"],
        "num_samples": 4,
        "steps": 2,
        "ranking": ["annealed-langevin", "smc", "guided@noise=0.1"],
        "candidates": {
            "annealed-langevin": cand(langevin_acceptance=0.55),
            "smc": cand(smc_min_ess=0.25),
            "guided@noise=0.1": cand(guidance_clipped_fraction=0.9),
        },
    }
    text = bench.choice_markdown(doc)
    table = text.split("Samplers' own diagnostics")[1]
    assert "MALA acceptance" in table and "SMC min ESS" in table and "trust region" not in table
    rows = [r for r in table.splitlines() if r.startswith("| `")]
    assert [r.split("|")[1].strip() for r in rows] == ["`annealed-langevin`", "`smc`"]
    assert "0.55" in rows[0] and "0.25" in rows[1] and rows[1].count(" - ") == 1
    assert bench.diagnostics_markdown({**doc, "ranking": ["guided@noise=0.1"]}) == ""
