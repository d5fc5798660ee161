"""Test-split summaries of rdjax.evaluate: the whole-split statistics and the bands of nu."""

import numpy as np
import pytest

from rdjax.eval.metrics import Metrics, band_edges, band_stats, summary_stats
from rdjax.eval.report import bands_markdown


def _metrics(E_U, l2T):
    E_U, l2T = np.asarray(E_U, float), np.asarray(l2T, float)
    return Metrics(l2T=l2T, E_u=2 * E_U, E_U=E_U, max_abs_U=np.ones_like(E_U))


def test_band_edges_cut_the_training_range_into_half_units():
    np.testing.assert_allclose(band_edges(4.0, 9.0), np.arange(4.0, 9.01, 0.5))
    np.testing.assert_allclose(band_edges(4.0, 4.2), [4.0, 4.2])  # narrower than a band
    assert len(band_edges(3.0, 10.0, width=1.0)) == 8
    np.testing.assert_allclose(band_edges(5.0, 5.0), [4.75, 5.25])  # a single-nu data set
    for bad in ((4.0, 9.0, 0.0), (4.0, 9.0, -0.5), (9.0, 4.0, 0.5), (4.0, np.nan, 0.5)):
        with pytest.raises(ValueError):
            band_edges(*bad)


def test_band_stats_medians_per_band_with_the_last_band_closed():
    nu = np.array([4.0, 4.2, 4.4, 4.6, 5.0, 3.9, 9.5])
    E_U = np.array([1.0, 3.0, 2.0, 10.0, 20.0, 99.0, 99.0])
    l2T = np.array([1e-5, 1e-3, np.nan, 1e-6, 2e-2, 0.0, 0.0])
    rows = band_stats({"mod": _metrics(E_U, l2T)}, nu, [4.0, 4.5, 5.0])
    assert [(r["nu_lo"], r["nu_hi"], r["n"]) for r in rows] == [(4.0, 4.5, 3), (4.5, 5.0, 2)]
    a, b = rows
    assert a["E_U_median"] == 2.0 and a["E_u_median"] == 4.0
    # a non-finite norm u(T) counts as unstable (inf), never as a small number
    assert a["l2T_median"] == 1e-3 and a["l2T_max"] == np.inf
    assert a["frac_stabilised"] == pytest.approx(2 / 3)
    # nu = 5.0 is the last edge: inside the last band; 3.9 and 9.5 are in none
    assert b["E_U_median"] == 15.0 and b["frac_stabilised"] == 0.5
    # the whole-split statistics are the same numbers over all cases
    s = summary_stats({"mod": _metrics(E_U, l2T)})["mod"]
    assert s["n"] == 7 and s["E_U_median"] == 10.0 and s["frac_stabilised"] == pytest.approx(5 / 7)
    assert s["E_U_p90"] == pytest.approx(np.quantile(E_U, 0.9))
    assert s["l2T_p90"] == np.inf  # interpolated towards the NaN's inf (numpy: NaN)


def test_quantile_is_numpys_but_inf_towards_an_inf():
    from rdjax.eval.metrics import quantile

    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 10, 1000):
        v = rng.lognormal(size=n)
        for q in (0.0, 0.5, 0.9, 1.0):
            assert quantile(v, q) == np.quantile(v, q)
    inf = np.inf
    assert quantile([1.0, 2.0, inf], 0.5) == 2.0  # the median of 3: no interpolation
    assert quantile([1.0, 2.0, inf], 0.9) == inf  # between 2 and inf
    assert quantile([1.0] * 9 + [inf], 0.9) == inf  # 0.9 x 9 = 8.1: between 1 and inf
    assert quantile([1.0] * 10 + [inf], 0.9) == 1.0  # 0.9 x 10 = 9: exactly a finite one
    assert quantile([inf, inf], 0.5) == inf


def test_band_stats_refuses_bad_edges_and_mismatched_cases():
    m = {"mod": _metrics([1.0, 2.0], [0.0, 0.0])}
    with pytest.raises(ValueError, match="increasing"):
        band_stats(m, [4.0, 5.0], [5.0, 4.0])
    with pytest.raises(ValueError, match="cases"):
        band_stats(m, [4.0, 5.0, 6.0], [4.0, 9.0])


def test_bands_markdown_has_a_row_per_band_and_a_column_per_controller():
    nu = np.array([4.1, 4.7, 4.8])
    ms = {"backstepping": _metrics([0, 0, 0], [1e-7] * 3),
          "finetuned": _metrics([1e-2, 2e-2, 4e-2], [1e-6] * 3),
          "mod": _metrics([3e-2, 5e-2, 7e-2], [1e-5] * 3)}
    md = bands_markdown(band_stats(ms, nu, [4.0, 4.5, 5.0])).splitlines()
    assert md[0] == "| nu | n | mod | finetuned |"  # rdjax.evaluate.ORDER, backstepping left out
    assert md[2] == "| 4-4.5 | 1 | 3.00e-02 / 1.0e-05 | 1.00e-02 / 1.0e-06 |"
    assert md[3] == "| 4.5-5 | 2 | 6.00e-02 / 1.0e-05 | 3.00e-02 / 1.0e-06 |"


def test_eval_outputs_are_staged_stale_ones_removed_and_a_failure_changes_nothing(tmp_path):
    from rdjax.eval.report import EVAL_FILES
    from rdjax.io import staged_files as _staged

    final = tmp_path / "eval"
    final.mkdir()
    for name in ("table1.json", "test_stats.json", "robustness.md"):
        (final / name).write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with _staged(final, EVAL_FILES) as out:
            (out / "table1.json").write_text("new")
            raise RuntimeError("boom")
    assert {p.name: p.read_text() for p in final.iterdir()} == {
        "table1.json": "old", "test_stats.json": "old", "robustness.md": "old"}
    with _staged(final, EVAL_FILES) as out:  # a run without a test split
        (out / "table1.json").write_text("new")
    # this run's output replaces the old one, the one it did not make is gone, and what
    # another command wrote there (rdjax robustness) stays; no staging folder is left behind
    assert {p.name: p.read_text() for p in final.iterdir()} == {
        "table1.json": "new", "robustness.md": "old"}
    assert [p.name for p in tmp_path.iterdir()] == ["eval"]


def test_checkpoint_roles_come_from_the_models_files_and_a_repeated_role_is_refused(tmp_path):
    import shutil
    from pathlib import Path

    from rdjax.errors import UserError
    from rdjax.eval.controllers import _role_of, load_controllers

    pre = Path(__file__).resolve().parents[2] / "pretrained"
    if not (pre / "paper-mod").exists():
        pytest.skip("the committed models are not in this checkout")
    for name, role in (("paper-mod", "mod"), ("paper-mse", "mse"), ("paper-deeponet", "deeponet"),
                       ("paper-finetuned", "finetuned"),
                       ("paper-05ms-lti-lead", "lti"),
                       ("paper-05ms-lti-floor-finetuned", "lti-finetuned"),
                       ("paper-kernel-operator", "kernel-operator")):
        assert _role_of(str(pre / name)) == (role, str(pre / name)), name
    # a folder's name says nothing: a copy of the supervised LSTM named like a fine-tuned LTI
    fake = tmp_path / "deeponet-lti-finetuned"
    shutil.copytree(pre / "paper-mod", fake)
    assert _role_of(str(fake))[0] == "mod"
    assert _role_of(f"finetuned={pre / 'paper-mod'}") == ("finetuned", f"{pre / 'paper-mod'}")
    with pytest.raises(UserError, match="not found"):
        _role_of(str(tmp_path / "nothing"))
    with pytest.raises(UserError, match="role mod is already given to"):
        load_controllers(tmp_path, [str(pre / "paper-mod"), str(fake)])
    with pytest.raises(UserError, match="role kernel-operator is already given"):
        load_controllers(tmp_path, ["kernel-operator=x", "kernel-operator=y"])


def test_a_model_of_another_config_is_refused_with_its_config_named():
    """The model says which config it was trained with: evaluating it under another one is
    refused with a line naming both (not a dt message, not silently)."""
    from pathlib import Path

    from rdjax.config import get_config
    from rdjax.data.sampling import sim_config
    from rdjax.errors import UserError
    from rdjax.eval.controllers import build_controllers

    pre = Path(__file__).resolve().parents[2] / "pretrained"
    if not (pre / "paper-05ms-lti-lead").exists():
        pytest.skip("pretrained/paper-05ms-lti-lead is not in this checkout")
    for name in ("paper", "paper-1ms"):
        cfg = get_config(name)
        with pytest.raises(UserError, match=r"trained with config paper-05ms \(a 0.5 ms "
                                            rf"controller\), not {name}; evaluate it with "
                                            r"--config paper-05ms"):
            build_controllers(cfg, sim_config(cfg.data), Path("."),
                              [f"lti={pre / 'paper-05ms-lti-lead'}"], lambda s: None)


def test_the_targets_line_names_who_meets_table1_and_where_the_others_miss():
    from rdjax.eval.report import targets_summary

    row = lambda nu, c, l2T, E: dict(nu=nu, controller=c, l2T=l2T, E_u=E, E_U=E)
    rows = [row(4.3, "backstepping", 1e-6, None), row(4.3, "kernel-operator", 1e-6, 3e-3),
            row(4.3, "mod", 2e-4, 5e-3), row(6.5, "kernel-operator", 1e-7, 1e-2),
            row(6.5, "mod", 1e-6, 2e-2), row(6.5, "open-loop", 1e9, 1.0)]
    line = targets_summary(rows)
    assert "met by kernel-operator;" in line  # 1e-2 itself meets the target
    assert "missed by mod (norm u(T) at nu 4.3, E_u at nu 6.5)" in line
    assert "backstepping" not in line and "open-loop" not in line
    assert targets_summary([row(4.3, "mod", 1.0, 0.5)]).endswith(
        "met by none; missed by mod (norm u(T) at nu 4.3).")
