"""Config validation at load time: choices, ranges, types, unknown keys, --set parsing, no mutation."""

from __future__ import annotations

import json

import pytest

from inloc.cli import main
from inloc.config import PRESETS, Config, get_config
from inloc.errors import InLocError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate_and_round_trip(name, tmp_path):
    cfg = get_config(name)
    cfg.save(tmp_path / "c.json")
    assert Config.load(tmp_path / "c.json") == cfg


@pytest.mark.parametrize(
    "key, value, match",
    [
        (
            "pv.point_source",
            "scna",
            r"pv.point_source: 'scna' is not allowed; choose one of 'scan', 'nearby' "
            r"\(did you mean 'scan'\?\)",
        ),
        ("retrieval.method", "NetVLAD", "one of 'densevlad', 'netvlad'"),
        ("retrieval.top_k", 0, "retrieval.top_k: must be >= 1"),
        ("pnp.confidence", 1.5, "pnp.confidence: must be <= 1"),
        ("pv.render_scale", -0.5, "pv.render_scale"),
        ("homography.threshold_rel", 0.0, "must be > 0"),
        ("retrieval.top_k", 2.5, "expected an integer"),
        ("homography.enabled", "yes", "expected true or false"),
        ("retrieval.densevlad.bin_sizes", [4, 0], r"bin_sizes\[1\]: must be >= 1"),
        ("evaluation.fine_threshold", [0.05], "expected 2 values"),
        ("pnp.threshold_deg", float("nan"), "NaN"),
    ],
)
def test_bad_values_rejected_naming_the_key(key, value, match):
    with pytest.raises(InLocError, match=match):
        get_config().replace(**{key: value})


def test_unknown_keys_suggest_the_close_one(tmp_path):
    with pytest.raises(InLocError, match=r"unknown config key 'retrieval.topk' \(did you mean 'retrieval.top_k'\?\)"):
        get_config().replace(**{"retrieval.topk": 5})
    with pytest.raises(InLocError, match=r"did you mean 'pv.point_source'"):
        Config.from_dict({"pv": {"point_sourc": "scan"}})
    d = get_config().to_dict()
    d["matching"]["refine"] = "parabol"
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(InLocError, match=r"c.json: config matching.refine: 'parabol' is not allowed.*'parabola'"):
        Config.load(tmp_path / "c.json")


def test_valid_values_are_converted_to_the_field_type():
    cfg = get_config().replace(
        **{"retrieval.densevlad.bin_sizes": [3, 5], "pv.nearby_radius_m": 2, "baselines.match_ratio": None}
    )
    assert cfg.retrieval.densevlad.bin_sizes == (3, 5)
    assert isinstance(cfg.pv.nearby_radius_m, float) and cfg.pv.nearby_radius_m == 2.0
    assert cfg.baselines.match_ratio is None


def test_off_values_of_acceptance_thresholds_load(tmp_path):
    """ "off" is inf for the strong_* fallbacks (the rule before issue 17): such a config, e.g. the one a
    database stored at build time, must load and replay (it once failed the Fraction range check)."""
    cfg = get_config().replace(**{"acceptance.strong_coverage": float("inf"), "acceptance.distinct_views": "image"})
    cfg.save(tmp_path / "c.json")
    assert "Infinity" in (tmp_path / "c.json").read_text()
    assert Config.load(tmp_path / "c.json").acceptance.strong_coverage == float("inf")
    with pytest.raises(InLocError, match="acceptance.strong_coverage: must be >= 0"):
        get_config().replace(**{"acceptance.strong_coverage": -0.1})
    with pytest.raises(InLocError, match="did you mean 'scan_or_pose'"):
        get_config().replace(**{"acceptance.distinct_views": "scan_or_pos"})


def test_set_strings_parsed_to_the_field_type():
    cfg = get_config().replace_text(
        {
            "retrieval.top_k": "7",
            "pv.render_scale": "0.25",
            "homography.enabled": "false",
            "pv.fill_holes": "TRUE",
            "retrieval.restrict_to_floor": "none",
            "acceptance.strong_pv_score": "inf",
            "retrieval.densevlad.bin_sizes": "4,6,8",
            "evaluation.thresholds_m": "[0.1, 0.2]",
            "pv.point_source": "scan",
            "retrieval.netvlad_weights": "/x/w.pth",
        }
    )
    assert cfg.retrieval.top_k == 7 and cfg.pv.render_scale == 0.25
    assert cfg.homography.enabled is False and cfg.pv.fill_holes is True
    assert cfg.retrieval.restrict_to_floor is None and cfg.acceptance.strong_pv_score == float("inf")
    assert cfg.retrieval.densevlad.bin_sizes == (4, 6, 8) and cfg.evaluation.thresholds_m == (0.1, 0.2)
    assert cfg.pv.point_source == "scan" and cfg.retrieval.netvlad_weights == "/x/w.pth"
    assert get_config().replace_text({"pv.render_scale": "none"}).pv.render_scale is None
    for k, v, match in [
        ("retrieval.top_k", "ten", "expected int >= 1, got 'ten'"),
        ("homography.enabled", "maybe", "expected true or false"),
        ("dense.kind", "sift", "choose one of 'rootsift', 'vgg16'"),
        ("pv.render_scale", "big", "expected float > 0 or none"),
    ]:
        with pytest.raises(InLocError, match=match):
            get_config().replace_text({k: v})


def test_cli_set_errors_are_clear(capsys, tmp_path):
    assert main(["evaluate-retrieval", str(tmp_path), "--set", "retrieval.top_k=abc"]) == 2
    assert "retrieval.top_k: expected int >= 1, got 'abc'" in capsys.readouterr().err
    assert main(["evaluate-retrieval", str(tmp_path), "--set", "retreival.top_k=3"]) == 2
    assert "did you mean 'retrieval.top_k'" in capsys.readouterr().err


def test_replace_never_mutates_the_original():
    cfg = get_config()
    before = cfg.to_dict()
    other = cfg.replace(**{"pv.enabled": False, "dense": get_config("fast").dense})
    assert cfg.to_dict() == before and other.pv.enabled is False and other.dense.binarize is True
    other.pv.max_scans = 1
    assert cfg.pv.max_scans == before["pv"]["max_scans"]


def test_localizer_and_ablation_do_not_mutate_the_callers_config(tiny_db, tiny_building):
    from inloc import Localizer
    from inloc.baselines.ablation import run_ablation
    from inloc.datasets.inloc_layout import read_inloc_layout

    cfg = get_config("fast").replace(**{"retrieval.top_k": 5})
    before = cfg.to_dict()
    loc = Localizer(tiny_db, cfg)
    assert loc.config.dense == Localizer(tiny_db).config.dense  # the built feature settings are used...
    assert cfg.to_dict() == before  # ...in a new Config
    assert loc.config.retrieval.top_k == 5
    ds = read_inloc_layout(tiny_building)
    q = ds.queries[:1]
    run_ablation(tiny_db, q, {q[0].name: q[0].pose}, None, cfg, rows=["global_dense"], progress=False)
    assert cfg.to_dict() == before


def test_config_files_with_removed_options_still_load(tmp_path):
    """A config.json written before issue 25 (a database's, a run's) loads when its removed options hold the
    behaviour that was kept; any other value names the removal; the caller's dict is not modified."""
    old = get_config().to_dict()
    old["matching"].update(fine_gemm="numpy", compact_windows=True, chunk=1024, fine_subsample=1)
    old["pv"].update(shared_query_grid=False, contrast_measure="mass")
    old["retrieval"]["netvlad_bf16"] = False
    snapshot = json.dumps(old, sort_keys=True)
    assert Config.from_dict(old) == get_config()
    assert json.dumps(old, sort_keys=True) == snapshot
    (tmp_path / "c.json").write_text(json.dumps(old))
    assert Config.load(tmp_path / "c.json") == get_config()
    for key, value in (
        ("matching.fine_gemm", "torch"),
        ("matching.fine_subsample", 2),
        ("pv.shared_query_grid", True),
        ("retrieval.netvlad_bf16", True),
    ):
        section, leaf = key.split(".")
        bad = get_config().to_dict()
        bad[section][leaf] = value
        with pytest.raises(InLocError, match=f"{key}.*removed"):
            Config.from_dict(bad)
    with pytest.raises(InLocError, match="parabola"):  # a removed choice: the choices left are named
        get_config().replace(**{"matching.refine": "parabola2"})
    with pytest.raises(InLocError, match="unknown config key"):  # removed keys are not settable
        get_config().replace(**{"matching.fine_gemm": "numpy"})
