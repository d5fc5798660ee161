"""The committed paper-size models reproduce their committed Table 1 (pretrained/*.json).

Guards the promise that `rdjax eval --checkpoint pretrained/...` gives the README's numbers
on any machine: a change to the model, the normaliser, the checkpoint format or the simulator
that alters a trained controller's closed loop fails here."""

import functools
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.models.checkpoint import model_role
from rdjax.models.controller import load_neural_controller
from rdjax.models.kernel_operator import load_checked, predict_gains
from rdjax.numerics.simulate import BACKSTEPPING

PRE = Path(__file__).resolve().parents[1] / "pretrained"
# the tables of the models that left HEAD (issue #21; pretrained/README.md says how to get one
# back), among them the 1 ms Table 1 whose backstepping rows test_hold_floors_... checks
TABLES = PRE.parent / "docs" / "results" / "tables"

# the model index (pretrained/index.json, written by experiments/model_cards.py from the models'
# own files): every network reproduces its committed Table 1; paper-mod in the default tier,
# the rest in the slow one
INDEX = json.loads((PRE / "index.json").read_text())["models"] if (PRE / "index.json").is_file() \
    else []
KINDS = {"deeponet-lstm": "neural", "deeponet-lti": "deeponet-lti", "deeponet": "deeponet"}
CASES = [
    pytest.param(m["config"], m["table1"], m["role"], m["name"], KINDS[m["kind"]],
                 marks=() if m["name"] == "paper-mod" else pytest.mark.slow, id=m["name"])
    for m in INDEX if m["kind"] != "kernel-operator"
]


def test_the_index_describes_every_committed_model_and_blesses_nine():
    names = {m["name"] for m in INDEX}
    folders = {d.name for d in PRE.iterdir() if (d / "checkpoints").is_dir()}
    assert names == folders
    blessed = {m["name"] for m in INDEX if m["blessed"]}
    # issue #24: paper-mod and paper-05ms-finetuned-sm2 stay at their paths, unblessed (their
    # loops do not decay on the whole long-horizon grid)
    assert blessed == {"paper-mse", "paper-deeponet", "paper-finetuned",
                       "paper-kernel-operator", "paper-05ms-lstm-lead", "paper-05ms-lti-lead",
                       "paper-05ms-lti-floor-finetuned", "paper-05ms-lstm-swa",
                       "paper-05ms-lstm-swa2"}
    grid = json.loads((PRE / "long_horizon_grid.json").read_text())
    for m in INDEX:  # a blessed LSTM decays on the whole grid, as its record says
        if m["kind"] == "deeponet-lstm":
            assert m["long_horizon_grid"] == grid[m["name"]]["decays_everywhere"], m["name"]
            assert not m["blessed"] or m["long_horizon_grid"], m["name"]
    for m in INDEX:
        assert (PRE / m["name"] / "README.md").is_file(), m["name"]
        assert (PRE / m["table1"]).is_file(), m["name"]
        assert model_role(PRE / m["name"]) == m["role"], m["name"]


def _script(name, *args):
    """Run experiments/<name> with this interpreter; the CompletedProcess (text output)."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, str(PRE.parent / "experiments" / name),
                           *map(str, args)], capture_output=True, text=True)


@functools.cache
def _experiment(name):
    """experiments/<name> imported as a module (experiments/ is not a package)."""
    path = PRE.parent / "experiments" / name
    spec = importlib.util.spec_from_file_location(f"experiments_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _main(name, *args):
    """The rows of experiments/<name>'s main() for these command-line arguments."""
    return _experiment(name).main([str(a) for a in args])


@pytest.mark.parametrize("config,table,role,dirname,kind", CASES)
def test_pretrained_reproduces_table1(config, table, role, dirname, kind):
    if not (PRE / dirname).exists() or not (PRE / table).exists():
        pytest.skip(f"pretrained/{dirname} or pretrained/{table} is not in this checkout")
    rows = [r for r in json.loads((PRE / table).read_text()) if r["controller"] == role]
    assert len(rows) == 3, f"{table} should hold the three Table 1 cases of {role}"
    cfg = get_config(config)
    sim = sim_config(cfg.data)
    ld = load_neural_controller(PRE / dirname, kind=kind)
    every = ld.control_every(sim.dt_sample)
    nus = [r["nu"] for r in rows]
    lams, u0s = table1_cases(sim.x, nus)
    m, _ = evaluate_cases(lams, u0s, cfg=sim, controllers={role: (ld.controller, every)},
                          params={role: ld.params}, chunk=len(nus))
    for i, r in enumerate(rows):
        # float32 network: a few ulps of drift between CPUs may grow along a 2 s closed loop,
        # so the relative errors are held to 1 %, the final state (down to 1e-9) to 10 %
        np.testing.assert_allclose(m[role].E_U[i], r["E_U"], rtol=1e-2, err_msg=f"E_U nu={r['nu']}")
        np.testing.assert_allclose(m[role].E_u[i], r["E_u"], rtol=1e-2, err_msg=f"E_u nu={r['nu']}")
        np.testing.assert_allclose(m[role].l2T[i], r["l2T"], rtol=1e-1, err_msg=f"l2T nu={r['nu']}")


def test_robustness_studies_name_their_models_and_the_cards_quote_their_amplitude_rows():
    """experiments/model_cards.py's ROBUSTNESS says which committed model holds each role of
    pretrained/robustness-mismatch-*.json: each role's nominal rows are that model's committed
    Table 1 (E_U to 2e-3); every committed model is in one study, and its card quotes the
    amplitude scenario's worst E_U per a and where the loop was lost."""
    cards = _experiment("model_cards.py")
    seen = set()
    for fname, roles in cards.ROBUSTNESS.items():
        rows = json.loads((PRE / fname).read_text())
        for role, name in roles.items():
            m = next(m for m in INDEX if m["name"] == name)
            t1 = {r["nu"]: r for r in json.loads((PRE / m["table1"]).read_text())
                  if r["controller"] == m["role"]}
            nominal = [r for r in rows if r["scenario"] == "nominal" and r["controller"] == role]
            # (the study runs its cases in other batches: float32 sums in another order)
            assert len(nominal) == 3 and all(r["E_U"] == pytest.approx(t1[r["nu"]]["E_U"],
                                                                       rel=2e-3)
                                             for r in nominal), (fname, role, name)
            fname_, worst, lost = cards.amplitude_of(name)
            assert fname_ == fname and list(worst) == [0.1, 0.3, 1.0, 3.0, 10.0]
            assert worst[1.0] == pytest.approx(max(t1[nu]["E_U"] for nu in t1), rel=2e-3)
            card = (PRE / name / "README.md").read_text()
            assert "| worst E_U over nu | " + " | ".join(f"{v:.3e}" for v in worst.values()) \
                in card, name
            assert ("Not stabilised: " + ("; ".join(lost) if lost else "none") + ".") in card
            seen.add(name)
    assert seen == {m["name"] for m in INDEX}
    lead = cards.amplitude_of("paper-05ms-lstm-lead")
    assert lead[2] == ["a = 10 at nu 4.3"]  # docs/results/robustness.md, "Amplitude"


def test_pretrained_kernel_operator_reproduces_table1():
    """The committed kernel operator, in the one checkpoint format, loads and gives its rows of
    the committed Table 1 (its gains feed the exact float64 law: tight tolerances)."""
    if not (PRE / "paper-kernel-operator").exists():
        pytest.skip("pretrained/paper-kernel-operator is not in this checkout")
    rows = [r for r in json.loads((PRE / "table1.json").read_text())
            if r["controller"] == "kernel-operator"]
    cfg = get_config("paper")
    sim = sim_config(cfg.data)
    op = load_checked(PRE / "paper-kernel-operator", sim.nx)
    lams, u0s = table1_cases(sim.x, [r["nu"] for r in rows])
    gains_fn = lambda pr, lam: predict_gains(op.graphdef, pr[0], pr[1], lam, op.cfg)
    m, _ = evaluate_cases(lams, u0s, cfg=sim, controllers={"ko": (BACKSTEPPING, 1, gains_fn)},
                          params={"ko": (op.params, op.nrm)}, chunk=len(rows))
    for i, r in enumerate(rows):
        np.testing.assert_allclose(m["ko"].E_U[i], r["E_U"], rtol=2e-3, err_msg=f"nu={r['nu']}")
        np.testing.assert_allclose(m["ko"].l2T[i], r["l2T"], rtol=1e-4, err_msg=f"nu={r['nu']}")


@pytest.mark.slow
def test_fine_grid_script_agrees_with_table1():
    """experiments/fine_grid.py: on a 0.1 ms grid the hold shows between the samples, but the
    2 ms fine-tuned controller's E_U stays within 2x of its committed Table 1
    (docs/results/paper-configuration.md: the 2 ms models change by at most 10 %)."""
    d, table = PRE / "paper-finetuned", PRE / "table1.json"
    if not d.exists() or not table.exists():
        pytest.skip("pretrained/paper-finetuned is not in this checkout")
    got = {row["nu"]: row["E_U"] for row in _main("fine_grid.py", d)}
    ref = {row["nu"]: row["E_U"] for row in json.loads(table.read_text())
           if row["controller"] == "finetuned"}
    assert set(got) == set(ref) == {4.3, 6.5, 8.8}
    for nu in ref:
        assert 0.5 * ref[nu] <= got[nu] <= 2.0 * ref[nu], (nu, got[nu], ref[nu])


@pytest.mark.slow
def test_hold_floors_script_reproduces_table1_and_halves_with_the_period():
    """experiments/hold_floors.py: at 1 ms it gives the sampled and digital backstepping rows
    of the committed 1 ms Table 1 (docs/results/tables/); at 0.5 ms both floors are about half
    (first order)."""
    table = TABLES / "table1-1ms.json"
    if not table.exists():
        pytest.skip("docs/results/tables/table1-1ms.json is not in this checkout")
    rows = _main("hold_floors.py", "--periods", "1e-3", "5e-4", "--nus", "6.5")
    assert {row["nu"] for row in rows} == {6.5}
    got = {(round(row["period"] * 1e3, 6), row["controller"]): (row["E_U"], row["E_u"])
           for row in rows}
    rows = {row["controller"]: row for row in json.loads(table.read_text()) if row["nu"] == 6.5}
    for name in ("sampled-backstepping", "digital-backstepping"):
        E_U, E_u = got[(1.0, name)]
        assert E_U == pytest.approx(rows[name]["E_U"], rel=1e-2), name
        assert E_u == pytest.approx(rows[name]["E_u"], rel=1e-2), name
        for k in range(2):
            assert 0.4 <= got[(0.5, name)][k] / got[(1.0, name)][k] <= 0.6, (name, got)
    # half a period of lead: E_u about ten times lower than digital backstepping's
    for h in (1.0, 0.5):
        assert got[(h, "digital-lead-0.5")][1] < 0.15 * got[(h, "digital-backstepping")][1], got


@pytest.mark.slow  # two main() runs, 13 s: the default tier is kept under its budget
def test_error_budget_gain_is_linear_and_largest_at_nu_6_5():
    """experiments/error_budget.py: the closed loop's gain on an added controller error does
    not depend on its size (the loop is linear), exceeds 2 at nu = 6.5 over 0.1-0.5 s and is
    below 0.5 at nu = 8.8 (README: why nu = 6.5 is the hard cell)."""
    gains = {}
    for v in (1e-3, 3e-2):
        rows = _main("error_budget.py", "--nus", 6.5, 8.8, "--windows", 0.1, 0.5, "--v", v)
        gains[v] = {row["nu"]: row["gain"] for row in rows}
    assert gains[1e-3] == pytest.approx(gains[3e-2], rel=1e-6)
    assert gains[1e-3][6.5] > 2.0 and gains[1e-3][8.8] < 0.5, gains
    with pytest.raises(UserError, match=r"^--windows takes pairs"):
        _main("error_budget.py", "--windows", 0.5, 0.1)


@pytest.mark.slow
def test_error_budget_closed_loop_matches_table1_05ms():
    """With a checkpoint the script's closed-loop E_U is the committed Table 1 cell, and at
    nu = 6.5 the network's own (teacher-forced) error is under half of it (7.3e-3 against
    1.94e-2 for paper-05ms-finetuned-sm2)."""
    d, table = PRE / "paper-05ms-finetuned-sm2", PRE / "table1-05ms-sm2.json"
    if not d.exists() or not table.exists():
        pytest.skip("pretrained/paper-05ms-finetuned-sm2 is not in this checkout")
    rows = _main("error_budget.py", "--nus", 6.5, "--windows", 0.1, 0.5, "--checkpoint", d)
    (row,) = [x for x in rows if "checkpoint" in x]
    ref = [x for x in json.loads(table.read_text())
           if x["nu"] == 6.5 and x["controller"] == "finetuned"][0]
    assert row["E_U_closed_loop"] == pytest.approx(ref["E_U"], rel=1e-3)
    assert row["E_U_teacher_forced"] < 0.5 * row["E_U_closed_loop"]


def test_nu_sweep_centres_are_table1_and_the_window_brackets_them():
    """experiments/nu_sweep.py: the centre of each window is the committed Table 1 cell, and
    min <= centre, median <= max over the window."""
    d, table = PRE / "paper-05ms-finetuned-sm2", PRE / "table1-05ms-sm2.json"
    if not d.exists() or not table.exists():
        pytest.skip("pretrained/paper-05ms-finetuned-sm2 is not in this checkout")
    rows = _main("nu_sweep.py", "--config", "paper-05ms", d, "--n", 3, "--half-width", 0.1)
    windows = [w for w in rows if "window" in w]
    assert len(rows) == 9 + 3 and len(windows) == 3
    ref = {row["nu"]: row for row in json.loads(table.read_text())
           if row["controller"] == "finetuned"}
    for w in windows:
        nu = round(sum(w["window"]) / 2, 6)
        for k in ("l2T", "E_u", "E_U"):
            v = w[k]
            # as in test_pretrained_reproduces_table1: the float32 network drifts a little
            # with the batch it runs in
            assert v["centre"] == pytest.approx(ref[nu][k], rel=1e-1 if k == "l2T" else 1e-2)
            assert v["min"] <= min(v["centre"], v["median"]) <= max(v["centre"], v["median"]) \
                <= v["max"]
    with pytest.raises(UserError, match="--n must be odd"):
        _main("nu_sweep.py", d, "--n", 4)


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_compensator_poles_script_stable_compensator_and_the_known_plant_rates(tmp_path):
    """experiments/compensator_poles.py: the observer-based compensator p -> U is stable at
    every Table 1 nu (a damped pair is its slowest mode), the plant's open-loop growth rate
    is the one the simulator reproduces (14.30 at nu = 6.5; negative at 8.8, which is open-loop
    stable), and driven by a recorded backstepping run's p it returns that run's U.

    The one experiment run on the command line (the others call main()): its --json file holds
    the rows it prints, one JSON line each."""
    out = tmp_path / "poles.json"
    r = _script("compensator_poles.py", "--check", "--nus", 4.3, 6.5, 8.8, "--json", out)
    assert r.returncode == 0, r.stderr[-2000:]
    written = json.loads(out.read_text())
    assert written == [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    rows = {row["nu"]: row for row in written}
    assert set(rows) == {4.3, 6.5, 8.8}
    for nu, row in rows.items():
        re0, im0 = row["compensator_poles"][0]
        assert re0 == pytest.approx(row["compensator_max_real"], abs=1e-3)
        assert re0 < -10.0 and abs(im0) > 10.0, (nu, row)
        assert row["U_rel_err_on_recorded_p"] < 1e-3, (nu, row)
    assert rows[6.5]["plant_growth_rate"] == pytest.approx(14.30, abs=0.01)
    assert rows[4.3]["plant_growth_rate"] > 0 > rows[8.8]["plant_growth_rate"]
    r = _script("compensator_poles.py", "--dt", 0)
    assert r.returncode != 0 and "--dt must be positive" in r.stderr


@pytest.mark.slow  # 22 s; the default tier checks the matrix against the simulator (test_certify)
def test_lti_certificate_agrees_with_the_simulated_closed_loop():
    """experiments/lti_certificate.py on the blessed fine-tuned DeepONet-LTI: certified stable
    at nu = 6.5 (at its 7 s^-1 decay floor) and 9.5, unstable at 10
    (docs/results/decay-floor-finetuning.md), and at 10 the simulated closed loop grows at the
    certified rate (the slowest mode dominates the second half of the 2 s horizon)."""
    import jax.numpy as jnp

    from rdjax.data.sampling import sim_config
    from rdjax.numerics.families import chebyshev_lam
    from rdjax.numerics.simulate import simulate_jit

    d = PRE / "paper-05ms-lti-floor-finetuned"
    if not d.exists():
        pytest.skip("pretrained/paper-05ms-lti-floor-finetuned is not in this checkout")
    rows = {row["nu"]: row for row in _main("lti_certificate.py", d, "--nus", 6.5, 9.5, 10)}
    assert rows[6.5]["stable"] and rows[9.5]["stable"] and not rows[10.0]["stable"]
    assert rows[6.5]["rate_network"] == pytest.approx(-7.00, abs=0.02)
    assert rows[6.5]["rate_backstepping"] == pytest.approx(-np.pi**2, abs=1e-3)
    ld = load_neural_controller(d, kind="deeponet-lti")
    sim = sim_config(get_config("paper-05ms").data)
    x = jnp.asarray(sim.x)
    u0 = jnp.sin(jnp.pi * x).at[-1].set(0.0)
    tr = simulate_jit(chebyshev_lam(jnp.float64(10.0), x), u0, cfg=sim,
                      controller=ld.controller, params=ld.params)
    l2 = np.asarray(tr.l2)
    grow = np.log(l2[-1] / l2[len(l2) // 2]) / (sim.T / 2)  # over the second second
    assert grow == pytest.approx(rows[10.0]["rate_network"], rel=0.05)


@pytest.mark.slow  # 20 s
def test_floor_projection_probe_moves_the_slow_modes_of_the_committed_model():
    """experiments/floor_projection.py: the unprojected rows are the committed Table 1 of
    paper-05ms-lti-lead; the 7 s^-1 floor moves 13 modes and lowers norm u(T) at every nu
    (README table); an LSTM model or a rate past one e-fold per sample is refused."""
    d = PRE / "paper-05ms-lti-lead"
    if not d.exists():
        pytest.skip("pretrained/paper-05ms-lti-lead is not in this checkout")
    rows = _main("floor_projection.py", d, "--rates", 7)
    table = {row["nu"]: row for row in json.loads((PRE / "table1-05ms-lti-lead.json")
                                                   .read_text()) if row["controller"] == "lti"}
    base = {row["nu"]: row for row in rows if row["floor"] is None}
    proj = {row["nu"]: row for row in rows if row["floor"] == 7.0}
    assert set(base) == set(proj) == set(table) == {4.3, 6.5, 8.8}
    for nu, row in base.items():
        for k in ("l2T", "E_u", "E_U"):
            assert row[k] == pytest.approx(table[nu][k], rel=1e-3), (nu, k)
        assert proj[nu]["moved"] == 13
        assert proj[nu]["l2T"] < 0.2 * row["l2T"], nu
    with pytest.raises(UserError, match="positive rate below 2000 s\\^-1"):
        _main("floor_projection.py", d, "--rates", 1e4)
    with pytest.raises(UserError):
        _main("floor_projection.py", PRE / "paper-05ms-finetuned-sm2")


@pytest.mark.slow
def test_a_committed_model_runs_by_its_index_name_at_its_own_period(tmp_path, capsys):
    """`rdjax simulate` needs no period flag for a model, and takes the index name as well as
    the path: the committed Table 1 cell at nu = 6.5, printed."""
    from rdjax.cli import main

    out = tmp_path / "o.npz"
    for spec in ("paper-05ms-lti-floor-finetuned", str(PRE / "paper-05ms-lti-floor-finetuned")):
        assert main(["simulate", "--controller", "neural", "--checkpoint", spec, "--nu", "6.5",
                     "--u0-sine", "1", "--out", str(out)]) == 0
        line = capsys.readouterr().out
        assert "at 0.0005 s: norm u(T) = " in line, line
        l2T = float(line.split("norm u(T) = ")[1].split(",")[0])
        assert l2T == pytest.approx(5.610e-08, rel=1e-2), line  # Table 1, nu = 6.5


def test_model_folder_is_the_directory_holding_checkpoints_for_every_form_accepted():
    """model_folder: the committed model's directory from its index name, its path, its
    checkpoints/ and checkpoints/best folders; a folder with no model is a one-line error."""
    from rdjax.errors import UserError
    from rdjax.models.checkpoint import model_folder

    d = PRE / "paper-05ms-lstm-swa2"
    for spec in ("paper-05ms-lstm-swa2", d, d / "checkpoints", d / "checkpoints" / "best"):
        assert model_folder(spec).resolve() == d.resolve()
    assert (model_folder("paper-05ms-lstm-swa2") / "config.json").is_file()
    with pytest.raises(UserError, match="holds no rdjax checkpoints"):
        model_folder(PRE / "figures")
    with pytest.raises(UserError, match=r"not found: paper-05ms-lstm-swa3 \(a committed model: "
                       r"paper-05ms-lstm-swa, paper-05ms-lstm-swa2, "):
        model_folder("paper-05ms-lstm-swa3")  # a misspelt name: the near ones offered


# A network without the precise output (model.precise_zero false: every model trained before
# it) holds its loop on a float32 rounding floor near 1e-7 to 1e-6 in norm u, whose value, and
# so whether the loop "decays" (below 1e-6), "stalls" or "grows" there, depends on the CPU's
# rounding (measured: 2 of 88 grid verdicts differ between two machines); its rows are
# compared where the norm ends above FLOOR only, there as decays / does not.
FLOOR = 1e-5


@functools.cache
def _on_a_rounding_floor(name: str) -> bool:
    m = next((m for m in INDEX if m["name"] == name), None)
    if m is None or m["kind"] not in ("deeponet-lstm", "deeponet"):
        return False
    return not load_neural_controller(PRE / name, kind=None).config.model.precise_zero


def _same_record(fresh: dict, committed: dict, floored: bool, what) -> None:
    """One long-horizon row: the same verdict, and the same norms and climb after T = 2 s to
    1e-3 relative where above 1e-30 (the float floor of a decaying loop; two x86 CPUs, with
    and without AVX-512, differ by 1.4e-4 at most, on paper-05ms-lstm-swa2's norm u(5) at
    nu = 8.8); where ``floored``, only a row that ends above FLOOR, and there only decays or
    not."""
    if floored:
        if committed["l2_end"] > FLOOR:
            assert (fresh["verdict"] == "decays") == (committed["verdict"] == "decays"), what
    else:
        assert fresh["verdict"] == committed["verdict"], (what, fresh, committed)
    for f in ("l2_mid", "l2_before", "l2_end"):
        if committed[f] > (FLOOR if floored else 1e-30):
            assert fresh[f] == pytest.approx(committed[f], rel=1e-3), (what, f)
    if not floored and committed["climb"] is not None:
        assert fresh["climb"] == pytest.approx(committed["climb"], rel=1e-3), (what, "climb")


@pytest.mark.slow  # 80 s: every committed model to T = 30 s
@pytest.mark.parametrize("record", ["paper", "paper-05ms", "paper-05ms-lstm-lead",
                                    "paper-05ms-lstm-swa", "paper-05ms-lstm-swa2"])
def test_long_horizon_record_is_what_the_models_do(record):
    """pretrained/long_horizon-<record>.json (quoted on the cards) is a fresh run's: the same
    verdicts, and norms to 1e-3 relative where above 1e-30 (the LTI's float floor below; for a
    model on a float32 rounding floor, _same_record)."""
    mod = _experiment("long_horizon.py")
    committed = json.loads((PRE / f"long_horizon-{record}.json").read_text())
    fresh = mod.measure(record)
    key = lambda r: (r["nu"], r["controller"])
    old, new = ({key(r): r for r in rec["rows"]} for rec in (committed, fresh))
    assert old.keys() == new.keys() and committed["models"] == fresh["models"]
    for k, r in new.items():
        _same_record(r, old[k], _on_a_rounding_floor(fresh["models"].get(k[1], "")), k)
    # the DeepONet-LTI models and backstepping decay everywhere; what does not is on its card
    for m in INDEX:
        if m["name"] in committed["models"].values():
            card = (PRE / m["name"] / "README.md").read_text()
            assert f"Result: **{m['long_horizon']}**" in card, m["name"]
            if m["kind"] == "deeponet-lti":
                assert m["long_horizon"] == "decays", m["name"]
    assert all(r["verdict"] == "decays" for r in new.values()
               if r["controller"].endswith("backstepping"))


@pytest.mark.slow  # about 30 s per 0.5 ms model, 12 s per 2 ms one
@pytest.mark.parametrize("name", [m["name"] for m in INDEX if m["kind"] == "deeponet-lstm"])
def test_every_blessed_lstm_decays_on_the_long_horizon_grid(name):
    """Issue #24: on 11 nu across [4, 9] x 4 u0, norm u at T = 30 s is 10x below its value at
    5 s or below 1e-6, and, above 1e-6, has not grown over the last 10 s, for every DeepONet-LSTM
    the index blesses; the committed grid record (quoted on the cards) is a fresh run's."""
    fresh = _experiment("long_horizon.py").measure_grid(name)
    committed = json.loads((PRE / "long_horizon_grid.json").read_text())[name]
    assert len(fresh["rows"]) == len(committed["rows"])
    for a, b in zip(fresh["rows"], committed["rows"], strict=True):
        _same_record(a, b, _on_a_rounding_floor(name), (name, b["nu"], b["u0"]))
    blessed = next(m["blessed"] for m in INDEX if m["name"] == name)
    assert fresh["decays_everywhere"] or not blessed, fresh["fails"]


def test_weight_noise_moves_the_network_along_one_line_per_draw():
    """experiments/weight_noise.py: draw d is one direction, scaled by sigma (2 sigma moves
    every weight twice as far), another key another direction, and the normaliser is not
    touched."""
    import jax

    perturbed = _experiment("weight_noise.py").perturbed
    ld = load_neural_controller(PRE / "paper-05ms-lstm-lead")
    key = jax.random.key(3)
    one, two = (perturbed(ld.params, s, key) for s in (3e-5, 6e-5))
    other = perturbed(ld.params, 3e-5, jax.random.key(4))
    d1, d2, d3 = ([np.asarray(a) - np.asarray(b) for a, b in zip(
        jax.tree.leaves(p["net"]), jax.tree.leaves(ld.params["net"]), strict=True)]
        for p in (one, two, other))
    flat = lambda d: np.concatenate([a.ravel() for a in d])  # noqa: E731
    np.testing.assert_allclose(flat(d2), 2 * flat(d1), rtol=1e-2, atol=1e-6)  # float32 ulps
    assert 0.9 * 3e-5 < np.std(flat(d1)) < 1.1 * 3e-5
    assert abs(np.corrcoef(flat(d1), flat(d3))[0, 1]) < 0.05
    for a, b in zip(jax.tree.leaves(one["norm"]), jax.tree.leaves(ld.params["norm"]),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
