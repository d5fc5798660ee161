"""The whole job on the tiny preset: data -> train (mse, mod, ablation) -> eval -> fine-tune
-> the notebook example.  One module-scoped run; the stages run in this process through
``rdjax.cli.main`` (the console script's entry point), so that they share one JAX start-up."""

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from rdjax.cli import main

ROOT = Path(__file__).resolve().parents[2]


def rdjax(*args, check=True):
    """Run ``rdjax ARGS`` as the console script does; returncode, stdout and stderr."""
    argv = list(map(str, args))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse errors
            code = e.code
    r = SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
    if check and r.returncode != 0:
        raise AssertionError(f"rdjax {' '.join(argv)} failed:\n{r.stderr[-3000:]}")
    return r


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    wd = tmp_path_factory.mktemp("tiny")
    rdjax("data", "--config", "tiny", "--workdir", wd)
    rdjax("train", "--config", "tiny", "--loss", "mse", "--workdir", wd)
    rdjax("train", "--config", "tiny", "--loss", "mod", "--workdir", wd)
    rdjax("train", "--config", "tiny", "--loss", "mod", "--model", "deeponet", "--workdir", wd)
    rdjax("kernel-operator", "--config", "tiny", "--epochs", "50", "--workdir", wd)
    r = rdjax("eval", "--config", "tiny", "--workdir", wd)
    return wd, r


def test_eval_writes_table_stats_figures_report(run_dir):
    wd, r = run_dir
    rows = json.loads((wd / "eval" / "table1.json").read_text())
    names = {row["controller"] for row in rows}
    assert {"backstepping", "mse", "mod", "deeponet", "kernel-operator", "open-loop"} <= names
    assert {row["nu"] for row in rows} == {4.3, 6.5, 8.8}
    for row in rows:
        assert set(row) == {"nu", "ic", "controller", "l2T", "E_u", "E_U"}
        if row["controller"] == "backstepping":
            assert 0 < row["l2T"] < 2.0  # T = 0.5 s in the tiny preset: still decaying
        else:
            assert np.isfinite(row["E_U"]) and row["E_U"] > 0
    stats = json.loads((wd / "eval" / "test_stats.json").read_text())
    assert stats["backstepping"]["E_U_max"] == 0.0
    # T = 0.5 s: whether backstepping is below 1e-2 yet is the data set's own record
    from rdjax.config import get_config
    from rdjax.data.store import load_split

    ts = load_split(wd, get_config("tiny"), "test")
    n = stats["backstepping"]["n"]
    assert stats["backstepping"]["frac_stabilised"] == np.mean(ts.l2T[:n] <= 1e-2)
    bands = json.loads((wd / "eval" / "test_bands.json").read_text())
    for name in ("backstepping", "mod", "open-loop"):
        mine = [b for b in bands if b["controller"] == name]
        assert sum(b["n"] for b in mine) == n  # every test case in one band of [nu_min, nu_max]
        assert all(4.0 <= b["nu_lo"] < b["nu_hi"] <= 9.0 for b in mine)
    for f in ("surfaces.png", "control.png", "l2.png", "open_loop.png", "loss.png"):
        assert (wd / "eval" / f).stat().st_size > 10_000, f
    report = (wd / "report.md").read_text()
    assert "eval/control.png" in report and "| 6.5 | mod |" in report
    # the long-horizon check (tiny: eval.long_T = 3 s) beside Table 1
    long = json.loads((wd / "eval" / "long_horizon.json").read_text())
    assert {(r["nu"], r["controller"]) for r in long} == {
        (row["nu"], row["controller"]) for row in rows if row["controller"] != "open-loop"}
    assert all(r["T"] == 3.0 and r["verdict"] in ("decays", "stalls", "grows") for r in long)
    assert all(r["verdict"] == "decays" for r in long if r["controller"] == "backstepping")
    assert "## Long horizon (T = 3 s" in report and "long horizon (T = 3 s)" in r.stdout
    assert "By band of nu" in report


def test_notebook_example_runs(run_dir, tmp_path):
    wd, _ = run_dir
    fig = tmp_path / "nb.png"
    r = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "notebook_closed_loop.py"),
         str(wd / "models" / "deeponet-lstm-mod"), "--out", str(fig)],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "E_U" in r.stdout and fig.stat().st_size > 5000


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_finetune_writes_a_loadable_model(run_dir, tmp_path):
    wd, _ = run_dir
    out = tmp_path / "ft"
    r = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--steps", "2", "--batch", "2",
              "--T", "0.5", "--n-val", "2", "--out", out, "--w-sup", "1", "--single-mode", "0.5",
              "--val-single-mode", "1")
    assert "fine-tuned 2 steps" in r.stdout
    hist = [json.loads(line) for line in (out / "finetune_history.jsonl").read_text().splitlines()]
    assert hist[0]["step"] == 0 and hist[-1]["step"] == 2
    assert all(np.isfinite(h["val"]) and 0 < h["val_E_tf_median"] for h in hist)
    from rdjax.models.checkpoint import find_checkpoint_root, read_meta
    from rdjax.models.controller import load_neural_controller

    # the validation set: the first --n-val val cases plus as many single-mode ones
    meta, _ = read_meta(find_checkpoint_root(out), "best")
    assert meta["finetune"]["config"]["n_val"] == 4
    for opt, val in (("--lti-min-rate", "5"), ("--lr-decay-scale", "10")):
        bad = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--out", tmp_path / "no",
                    opt, val, check=False)
        assert bad.returncode == 2 and "apply to a deeponet-lti model" in bad.stderr
        assert not (tmp_path / "no").exists()

    ld = load_neural_controller(out, kind="neural")
    assert ld.stride >= 1
    # the LSTM's own options are stored in the model it writes (tiny's period: 10 ms)
    cap = tmp_path / "cap"
    rdjax("finetune", "--config", "tiny", "--workdir", wd, "--steps", "1", "--batch", "2",
          "--T", "0.5", "--n-val", "2", "--out", cap, "--w-sup", "1", "--lstm-min-rate", "2",
          "--first-weight", "0.75", "--lead", "0.5", "--scale-max", "3", "--ema", "0.5")
    c = load_neural_controller(cap, kind="neural").config
    assert c.model.lstm_min_decay == pytest.approx(0.02) and c.model.precise_zero
    assert (c.model.first_weight, c.train.lead) == (0.75, 0.5)
    # --scale-max and --ema are in the run's record; the validation set has a scaled copy too
    fcap = read_meta(find_checkpoint_root(cap), "best")[0]["finetune"]["config"]
    assert (fcap["scale_max"], fcap["ema"], fcap["n_val"]) == (3.0, 0.5, 4)
    # rdjax blend of the source and the fine-tuned model: the alpha with the lowest
    # validation objective, written as a loadable model with those weights
    src = load_neural_controller(wd / "models" / "deeponet-lstm-mod", kind="neural")
    bl = tmp_path / "bl"
    r = rdjax("blend", "--config", "tiny", "--workdir", wd, "--a", wd / "models" /
              "deeponet-lstm-mod", "--b", out, "--alphas", "0,0.5,1", "--n-val", "2",
              "--out", bl)
    recs = [json.loads(line) for line in (bl / "blend_history.jsonl").read_text().splitlines()]
    assert [h["alpha"] for h in recs] == [0, 0.5, 1]
    best = min(recs, key=lambda h: h["val"])["alpha"]
    assert f"blend alpha = {best:g}" in r.stdout
    got = load_neural_controller(bl, kind="neural").params["net"]
    for x, y, z in zip(*(jax.tree.leaves(t) for t in (src.params["net"], ld.params["net"],
                                                       got)), strict=True):
        np.testing.assert_allclose(np.asarray(z), (1 - best) * np.asarray(x)
                                   + best * np.asarray(y), rtol=1e-6, atol=1e-7)
    # finetune.select=last keeps the final step; rdjax average writes the leafwise mean of
    # the source and that cycle end, with each input's and the average's validation record
    last = tmp_path / "last"
    r = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--steps", "2", "--batch", "2",
              "--T", "0.5", "--n-val", "2", "--out", last, "--from", out,
              "--set", "finetune.select=last", "--set", "finetune.val_every=1")
    hist_last = [json.loads(x) for x in (last / "finetune_history.jsonl").read_text().splitlines()]
    assert [h["step"] for h in hist_last] == [0, 1, 2] and "kept step 2," in r.stdout
    av = tmp_path / "av"
    r = rdjax("average", "--config", "tiny", "--workdir", wd, out, last, "--n-val", "2",
              "--out", av)
    recs = [json.loads(line) for line in (av / "blend_history.jsonl").read_text().splitlines()]
    assert [h["model"] for h in recs] == [str(out), str(last), "average"]
    assert "average of 2 models" in r.stdout
    assert recs[0]["val"] == pytest.approx(hist_last[0]["val"], rel=1e-5)  # out, validated
    got = load_neural_controller(av, kind="neural").params["net"]
    lastnet = load_neural_controller(last, kind="neural").params["net"]
    for x, y, z in zip(*(jax.tree.leaves(t) for t in (ld.params["net"], lastnet, got)),
                       strict=True):
        np.testing.assert_allclose(np.asarray(z), (np.asarray(x) + np.asarray(y)) / 2,
                                   rtol=1e-6, atol=1e-7)
    # --first-weight: the same weights, read with p_0 times W (stored in the model written)
    avw = tmp_path / "avw"
    rdjax("average", "--config", "tiny", "--workdir", wd, out, last, "--n-val", "2",
          "--first-weight", "0.5", "--out", avw)
    w = load_neural_controller(avw, kind="neural")
    assert w.config.model.first_weight == 0.5
    assert load_neural_controller(av, kind="neural").config.model.first_weight == \
        ld.config.model.first_weight
    for x, y in zip(jax.tree.leaves(w.params["net"]), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # --first-weight-search: the factor with the lowest validation median, every row recorded
    avs = tmp_path / "avs"
    r = rdjax("average", "--config", "tiny", "--workdir", wd, out, last, "--n-val", "2",
              "--first-weight-search", "1,0.5", "--search-n", "2", "--out", avs)
    rec = read_meta(find_checkpoint_root(avs), "best")[0]["blend"]
    rows = rec["first_weight_search"]
    assert [x["factor"] for x in rows] == [1.0, 0.5] and f"first weight {rec['first_weight']:.6g}" \
        in r.stdout
    w0 = ld.config.model.first_weight
    ok = [x for x in rows if x["stabilises_all"]] or rows
    assert rec["first_weight"] == pytest.approx(min(ok, key=lambda x: x["E_U_median"])["factor"]
                                                * w0)
    assert load_neural_controller(avs, kind="neural").config.model.first_weight == \
        pytest.approx(rec["first_weight"])
    r = rdjax("average", "--config", "tiny", "--workdir", wd, out, last, "--first-weight", "1",
              "--first-weight-search", "1,0.5", "--out", tmp_path / "bad", check=False)
    assert r.returncode == 2 and "not both" in r.stderr
    r = rdjax("average", "--config", "tiny", "--workdir", wd, out, last, "--search-n", "3",
              "--first-weight-search", "1,0.5", "--out", tmp_path / "bad", check=False)
    assert r.returncode == 2 and "--search-n must be in 1..2" in r.stderr
    r = rdjax("average", "--config", "tiny", "--workdir", wd, out, "--out", tmp_path / "bad",
              check=False)
    assert r.returncode == 2 and "two models or more" in r.stderr
    # rdjax select: every model on the same validation loops, the lowest median among those
    # that stabilise every loop copied whole, with every row; the searched average's row is
    # its own search row for the weight it kept (another path to the same closed loops)
    sel = tmp_path / "sel"
    r = rdjax("select", "--config", "tiny", "--workdir", wd, out, last, avs, "--out", sel)
    srec = json.loads((sel / "selection.json").read_text())
    rows = srec["candidates"]
    assert [x["model"] for x in rows] == [str(out), str(last), str(avs)]
    assert srec["validation_loops"] == 2
    kept = [x for x in rec["first_weight_search"]
            if x["first_weight"] == pytest.approx(rec["first_weight"])][0]
    assert rows[2]["E_U_median"] == pytest.approx(kept["E_U_median"], rel=1e-6)
    ok = [x for x in rows if x["stabilises_all"]] or rows
    assert srec["chosen"] == min(ok, key=lambda x: x["E_U_median"])["model"]
    assert f"selected {srec['chosen']}" in r.stdout
    chosen = load_neural_controller(srec["chosen"], kind="neural")
    copied = load_neural_controller(sel, kind="neural")
    assert copied.config == chosen.config
    for x, y in zip(jax.tree.leaves(copied.params), jax.tree.leaves(chosen.params), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    r = rdjax("select", "--config", "tiny", "--workdir", wd, out, "--out", tmp_path / "bad",
              check=False)
    assert r.returncode == 2 and "two models or more" in r.stderr
    r = rdjax("select", "--config", "tiny", "--workdir", wd, out, last, last / "checkpoints",
              "--out", tmp_path / "bad", check=False)
    assert r.returncode == 2 and f"{last / 'checkpoints'} is given twice" in r.stderr
    for bad in (last, last / "sub"):  # a model, or a folder inside one: refused
        r = rdjax("select", "--config", "tiny", "--workdir", wd, out, last, "--out", bad,
                  "--overwrite", check=False)
        assert r.returncode == 2 and f"is {last} or inside it" in r.stderr
    assert not (last / "sub").exists()
    r = rdjax("blend", "--config", "tiny", "--workdir", wd, "--a", out, "--b", out,
              "--alphas", "1.5", "--out", tmp_path / "bad", check=False)
    assert r.returncode == 2 and "--alphas must lie in [0, 1]" in r.stderr
    assert not (tmp_path / "bad").exists()
    # refuses to overwrite without --overwrite
    # (and --T defaults to the tiny data's horizon, 0.5 s: no complaint about it)
    r = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--steps", "1", "--batch", "1",
              "--n-val", "1", "--out", out, check=False)
    assert r.returncode == 2 and "--overwrite" in r.stderr, r.stderr
    # bad ranges and weights are refused before anything runs
    for bad, msg in ((("--nu-range", "9.5", "10"), "leaves 0 training cases"),
                     (("--nu-range", "7", "6"), "LO < HI"),
                     (("--single-mode", "-1"), "--single-mode must be a finite number >= 0"),
                     (("--w-sup", "nan"), "--w-sup must be"),
                     (("--n-val", "0"), "--n-val must be"),
                     (("--n-val", "1000"), "--n-val must be in [1, "),
                     (("--lr=-1e-5",), "--lr must be a positive number"),
                     (("--lr", "nan"), "--lr must be a positive number"),
                     (("--seed", "-1"), "--seed must be >= 0"),
                     (("--batch", "1000"), "--batch 1000 exceeds the 16 training cases")):
        r = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--steps", "1", "--batch",
                  "1", "--T", "0.5", *bad, "--out", tmp_path / "nr", check=False)
        assert r.returncode == 2 and msg in r.stderr, r.stderr
        assert not (tmp_path / "nr").exists()


def test_train_init_from_starts_at_the_source_weights(run_dir, tmp_path):
    """--init-from takes the source's weights (at a vanishing lr they stay put) and refuses a
    model of the other kind or of another network config."""
    import jax

    from rdjax.config import get_config
    from rdjax.errors import UserError
    from rdjax.models.checkpoint import init_from, load_trained

    wd, _ = run_dir
    (tmp_path / "data").symlink_to(wd / "data")
    src = wd / "models" / "deeponet-lstm-mod"
    rdjax("train", "--config", "tiny", "--loss", "mse", "--workdir", tmp_path, "--epochs", "1",
          "--lr", "1e-12", "--init-from", src, "--lead", "0.5", "--no-progress")
    a = load_trained(src)[4]
    new = load_trained(tmp_path / "models" / "deeponet-lstm-mse", which="latest")
    diffs = jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(x - y))), a, new[4]))
    assert max(diffs) < 1e-8, max(diffs)
    # the targets' lead is part of the model: stored, and a resume with another one refused
    assert new[0].train.lead == 0.5 and load_trained(src)[0].train.lead == 0.0
    r = rdjax("train", "--config", "tiny", "--loss", "mse", "--workdir", tmp_path, "--epochs",
              "2", "--no-progress", check=False)
    assert r.returncode == 2 and "lead=0.5" in r.stderr, r.stderr
    r = rdjax("train", "--config", "tiny", "--workdir", tmp_path, "--lead", "2", check=False)
    assert r.returncode == 2 and "--lead must be in [0, 1]" in r.stderr, r.stderr
    r = rdjax("train", "--config", "tiny", "--loss", "mod", "--workdir", tmp_path,
              "--init-from", wd / "models" / "deeponet-mod", check=False)
    assert r.returncode == 2 and "holds a deeponet model" in r.stderr
    assert not (tmp_path / "models" / "deeponet-lstm-mod").exists()
    with pytest.raises(UserError, match="its network differs .* in d_lam"):
        init_from(src, get_config("quick"), kind="deeponet-lstm")


@pytest.mark.slow  # five CLI runs, a training and a fine-tuning (45 s)
def test_train_lti_options_are_stored_and_checked(run_dir, tmp_path):
    """--lti-min-rate becomes model.lti_min_decay (rate x period) and bounds every mode (and
    in rdjax finetune projects a trained bank onto a higher floor);
    --first-weight is stored; each is refused for a model it does not apply to or out of
    range."""
    from rdjax.models.checkpoint import find_checkpoint_root, load_trained, read_meta
    from rdjax.models.registry import merge

    wd, _ = run_dir
    (tmp_path / "data").symlink_to(wd / "data")
    for args, msg in (  # tiny's period is 10 ms: rates below 100 s^-1
        (("--lti-min-rate", "8"), "applies to --model deeponet-lti only"),
        (("--model", "deeponet-lti", "--lti-min-rate", "1e4"), "positive rate below 100 s^-1"),
        (("--model", "deeponet-lti", "--first-weight", "2"),
         "--first-weight must be a number in [0, 1]"),
        (("--model", "deeponet", "--first-weight", "0.5"), "applies to a model with memory"),
    ):
        r = rdjax("train", "--config", "tiny", "--workdir", tmp_path, *args, check=False)
        assert r.returncode == 2 and msg in r.stderr, r.stderr
    rdjax("train", "--config", "tiny", "--workdir", tmp_path, "--model", "deeponet-lti",
          "--epochs", "1", "--lti-min-rate", "20", "--first-weight", "0.5", "--no-progress")
    lti = load_trained(tmp_path / "models" / "deeponet-lti-mse", which="latest")
    assert lti[0].model.lti_min_decay == pytest.approx(0.2)  # 20 s^-1 x 10 ms
    assert lti[0].model.first_weight == 0.5
    net = merge(lti[3], lti[4])
    assert net.first_weight == 0.5
    rates = np.real(np.asarray(net.bank.poles()[0])) / 1e-2
    assert np.all(rates <= -20.0 * (1 - 1e-5)), rates.max()
    # rdjax finetune --lti-min-rate projects the bank onto a higher floor and stores it (one
    # step: the warm-up's first learning rate is 0, so the output is the projection itself)
    out = tmp_path / "ft"
    bad = rdjax("finetune", "--config", "tiny", "--workdir", wd, "--from", tmp_path / "models" /
                "deeponet-lti-mse", "--lti-min-rate", "1e4", "--out", out, check=False)
    assert bad.returncode == 2 and "positive rate below 100 s^-1" in bad.stderr, bad.stderr
    assert not out.exists()
    rdjax("finetune", "--config", "tiny", "--workdir", wd, "--from", tmp_path / "models" /
          "deeponet-lti-mse", "--steps", "1", "--batch", "2", "--T", "0.5", "--n-val", "2",
          "--lti-min-rate", "40", "--lr-decay-scale", "10", "--out", out)
    ft = load_trained(out)
    assert ft[0].model.lti_min_decay == pytest.approx(0.4)
    assert json.loads((out / "config.json").read_text())["config"]["model"][
        "lti_min_decay"] == pytest.approx(0.4)
    after = np.real(np.asarray(merge(ft[3], ft[4]).bank.poles()[0])) / 1e-2
    assert np.all(after <= -40.0 * (1 - 1e-5)), after.max()
    fast = rates < -40.0
    np.testing.assert_allclose(after[fast], rates[fast], rtol=1e-5)
    meta = read_meta(find_checkpoint_root(out), "best")[0]
    assert meta["finetune"]["source_model"]["lti_min_decay"] == pytest.approx(0.2)
    assert meta["finetune"]["config"]["lr_decay_scale"] == 10.0


@pytest.mark.slow  # 50 s; rdjax.dagger's pieces are tested in tests/learn/test_dagger.py
def test_dagger_writes_the_best_of_source_and_rounds(run_dir, tmp_path):
    wd, _ = run_dir
    out = tmp_path / "dg"
    r = rdjax("dagger", "--config", "tiny", "--workdir", wd, "--rounds", "2", "--epochs", "1",
              "--cl-cases", "2", "--scale-max", "2", "--out", out)
    assert [p.name for p in tmp_path.iterdir()] == ["dg"]  # no temporary folder left
    rec = json.loads((out / "dagger.json").read_text())
    rounds = rec["rounds"]
    assert [x["round"] for x in rounds] == [0, 1, 2]
    key = lambda x: (x["cl_score"], x["cl_E_U_median"])
    assert key(rounds[rec["best_round"]]) == min(key(x) for x in rounds)
    # the aggregate grows by the kept rollouts of each round
    assert rounds[2]["n_train"] == rounds[1]["n_train"] + rounds[2]["rollouts_kept"]
    assert "DAgger: 2 rounds" in r.stdout and not (out / "rounds").exists()
    from rdjax.models.controller import load_neural_controller

    ld = load_neural_controller(out, kind="neural")
    src = load_neural_controller(wd / "models" / "deeponet-lstm-mod", kind="neural")
    same = all(np.array_equal(a, b) for a, b in zip(jax_leaves(ld.params["net"]),
                                                     jax_leaves(src.params["net"])))
    assert same == (rec["best_round"] == 0)
    bad = rdjax("dagger", "--config", "tiny", "--workdir", wd, "--rounds", "0", "--out",
                tmp_path / "dg0", check=False)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "dg0").exists()


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_closed_loop_selection_cases_include_the_amplitude_range(run_dir):
    """train.scale_max = S repeats the selection cases with u0 and U_ref times S."""
    from dataclasses import replace

    from rdjax.config import get_config
    from rdjax.data.sequences import load_closed_loop_cases

    wd, _ = run_dir
    cfg = get_config("tiny")
    base = load_closed_loop_cases(wd, cfg, 3)
    both = load_closed_loop_cases(wd, replace(cfg, train=replace(cfg.train, scale_max=2.5)), 3)
    n = base.lam.shape[0]  # the tiny val split holds 2
    assert n >= 2 and all(a.shape[0] == 2 * n for a in both)
    for a, b, c in zip(base, both, (1, 1, 1, 2.5, 2.5), strict=True):
        np.testing.assert_array_equal(b[:n], a)
        np.testing.assert_allclose(b[n:], c * np.asarray(a), rtol=1e-15)
