"""Resume states of the stages that are not `rdjax train`: a fine-tuning or kernel-operator run
stopped part-way and run again continues from its last resume state and ends with the weights
and history of an uninterrupted run, bit for bit (the batch RNG key and the optimiser state are
in the state; the kernel operator's epoch ep shuffles with fold_in(key, ep)).  A state of
another run is refused with one line; a DAgger work folder likewise.  The real command line
killed with SIGKILL: tests/cli/test_kill_resume.py (slow tier)."""

from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.config import FinetuneConfig, KernelOperatorConfig, get_config
from rdjax.errors import UserError
from rdjax.learn.finetune import finetune
from rdjax.learn.kernel_operator import train_kernel_operator
from rdjax.models.controller import LoadedController, neural_controller
from rdjax.models.normaliser import fit_normaliser
from rdjax.models.registry import ModelKind, init_params
from rdjax.models.resume import digest, load_resume, resume_path
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains_batch
from rdjax.numerics.simulate import SimConfig

CFG = get_config("tiny")
X = np.linspace(0, 1, CFG.data.nx)
DT = CFG.train.stride * CFG.data.dt_sample


class Stop(Exception):
    """Stands for the kill: raised from a progress callback."""


def _loaded():
    rng = np.random.default_rng(0)
    t = np.arange(51) * DT
    p = rng.normal(size=(8, 1)) * np.exp(-10 * t) * 3
    U = rng.normal(size=(8, 1)) * np.exp(-10 * t) * 5
    lam = np.asarray(chebyshev_lam(rng.uniform(4, 9, 8), X))
    nrm = fit_normaliser(lam, p, U, n_sensors=CFG.model.n_sensors, dt=DT, floor=1e-2)
    g, params = init_params(CFG.model, ModelKind.DEEPONET_LSTM, key=jax.random.key(0))
    ctrl, params = neural_controller(g, params, nrm, ModelKind.DEEPONET_LSTM)
    return LoadedController(ctrl, params, DT, CFG.data.nx, CFG, ctrl.kind, None,
                            CFG.train.stride, 0, Path("."))


def _leaves(tree):
    return [np.asarray(a) for a in jax.tree.leaves(tree)]


def _same(a, b):
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(x.dtype == y.dtype and np.array_equal(x, y)
                                      for x, y in zip(la, lb, strict=True))


def _untimed(hist):
    return [{k: v for k, v in h.items() if k != "seconds"} for h in hist]


@pytest.fixture(scope="module")
def ft_problem():
    sim = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.06,
                    dt_sample=CFG.data.dt_sample)
    lams = np.asarray(chebyshev_lam(jnp.asarray([8.3, 8.8, 9.0, 8.6, 8.1]), X))
    u0s = np.repeat(np.sin(np.pi * X)[None], 5, 0)
    u0s[:, -1] = 0.0
    fc = FinetuneConfig(steps=7, batch=2, lr=3e-3, val_every=1, n_val=2, resume_every=2)
    return _loaded(), (lams[:3], u0s[:3]), (lams[3:], u0s[3:]), sim, fc


def _surrogate_objective(monkeypatch, ft, obj):
    """A cheap stand-in for the closed loop (whose compile takes ~25 s), in both modules: a
    smooth function of every weight and of the cases drawn, so that the batch RNG key, the
    optimiser state and the best-so-far all have to be resumed exactly."""
    from rdjax.learn.finetune_objective import Reference

    def make_reference(sim):
        return jax.jit(jax.vmap(lambda lam, u0: Reference(lam, u0, u0, lam[:3])))

    def make_loss(controller, sim, every, fc):
        def loss(net, norm, lams, u0s, refs):
            c = jnp.mean(lams, axis=1) * 1e-3 + jnp.mean(refs.g1, axis=1)  # (B,)
            per = sum(jnp.mean((a[None].reshape(1, -1) - c[:, None]) ** 2, axis=1)
                      for a in jax.tree.leaves(net))
            return jnp.mean(per), {"E_U": per, "track": per, "tail": per, "l2T": per}
        return loss

    for mod in (ft, obj):
        monkeypatch.setattr(mod, "make_reference", make_reference)
        monkeypatch.setattr(mod, "make_loss", make_loss)


@pytest.fixture(params=["surrogate", pytest.param("closed-loop", marks=pytest.mark.slow)])
def objective(request, monkeypatch):
    """The fine-tuning programs built once for the calls of a test that differ only in
    resume_every (each call of finetune would otherwise compile its own: the same programs);
    "surrogate": the closed loop replaced by a cheap objective (the real one: slow, 30 s)."""
    import importlib

    ft = importlib.import_module("rdjax.learn.finetune")  # the package exports a function so named
    obj = importlib.import_module("rdjax.learn.finetune_objective")
    if request.param == "surrogate":
        _surrogate_objective(monkeypatch, ft, obj)
    memo = {}

    def once(name, fn, key):
        if (name, key) not in memo:
            memo[name, key] = fn()
        return memo[name, key]

    make_step, make_validator, make_reference = ft._make_step, ft.make_validator, \
        ft.make_reference
    same = lambda fc: replace(fc, resume_every=1)  # noqa: E731
    monkeypatch.setattr(ft, "_make_step", lambda ld, sim, fc, tx, norm: once(
        "step", lambda: make_step(ld, sim, fc, tx, norm), (id(ld), sim, same(fc))))
    monkeypatch.setattr(ft, "make_validator", lambda ld, va, *, sim, fc, sup_val: once(
        "val", lambda: make_validator(ld, va, sim=sim, fc=fc, sup_val=sup_val),
        (id(ld), id(va), sim, same(fc))))
    monkeypatch.setattr(ft, "make_reference", lambda sim: once(
        "ref", lambda: make_reference(sim), sim))


def test_finetune_stopped_and_rerun_ends_as_an_uninterrupted_run(ft_problem, tmp_path,
                                                                  objective):
    ld, tr, va, sim, fc = ft_problem
    path = resume_path(tmp_path / "out")

    def stop_at_5(rec, _net):  # the state of step 4 is the last one written before it
        if rec["step"] == 5:
            raise Stop

    with pytest.raises(Stop):
        finetune(ld, tr, va, sim=sim, fc=fc, resume=path, on_eval=stop_at_5)
    assert path.is_file()
    # another run's state is refused, naming the field; the resume interval is not the run's
    with pytest.raises(UserError, match="finetune.lr=0.003, but this run has finetune.lr=0.001"):
        finetune(ld, tr, va, sim=sim, fc=replace(fc, lr=1e-3), resume=path)
    seen = []
    net_b, hist_b, _ = finetune(ld, tr, va, sim=sim, fc=replace(fc, resume_every=3),
                                resume=path, log=seen.append)
    assert seen == [f"resumed from step 4 of 7 ({path})"]
    net_a, hist_a, _ = finetune(ld, tr, va, sim=sim, fc=fc)  # uninterrupted, no resume state
    assert [h["step"] for h in hist_a] == list(range(8))
    assert _untimed(hist_b) == _untimed(hist_a)
    assert len({h["val"] for h in hist_a}) == 7  # every step but the first (lr 0) moved it
    assert _same(net_b, net_a)


def test_ema_validates_the_moving_average_of_the_iterates(ft_problem, tmp_path, objective):
    """finetune.ema = 0.5: the network validated (and returned as the best) at step s is
    e_s = 0.5 e_(s-1) + 0.5 n_s with e_0 the source and n_s the iterate of the run without
    the average (the optimiser's path does not depend on it); a run stopped and rerun ends
    as an uninterrupted one, the average included."""
    ld, tr, va, sim, fc = ft_problem
    seen = {0.0: [], 0.5: []}
    for d in seen:
        finetune(ld, tr, va, sim=sim, fc=replace(fc, ema=d),
                 on_eval=lambda rec, net, d=d: seen[d].append(_leaves(net)))
    iterates, validated = seen[0.0], seen[0.5]
    assert len(iterates) == len(validated) == fc.steps + 1
    e = iterates[0]
    for s in range(1, fc.steps + 1):
        e = [(0.5 * a + 0.5 * b).astype(b.dtype) for a, b in zip(e, iterates[s], strict=True)]
        assert all(np.allclose(x, y, rtol=1e-6, atol=0) for x, y in zip(validated[s], e))
    assert not all(np.array_equal(x, y) for x, y in zip(validated[-1], iterates[-1]))
    fe = replace(fc, ema=0.5)
    path = resume_path(tmp_path / "out")

    def stop_at_5(rec, _net):
        if rec["step"] == 5:
            raise Stop

    with pytest.raises(Stop):
        finetune(ld, tr, va, sim=sim, fc=fe, resume=path, on_eval=stop_at_5)
    net_b, hist_b, _ = finetune(ld, tr, va, sim=sim, fc=fe, resume=path)
    net_a, hist_a, _ = finetune(ld, tr, va, sim=sim, fc=fe)
    assert _untimed(hist_b) == _untimed(hist_a) and _same(net_b, net_a)


def test_kernel_operator_stopped_and_rerun_ends_as_an_uninterrupted_run(tmp_path):
    rng = np.random.default_rng(0)
    lam = np.asarray(chebyshev_lam(jnp.asarray(rng.uniform(4, 9, 10)), X))
    k1, g1 = (np.asarray(a) for a in gains_batch(jnp.asarray(lam), SimConfig().kernel))
    data = (lam[:8], k1[:8], g1[:8], lam[8:], k1[8:], g1[8:])
    kc = KernelOperatorConfig(width=16, depth=1, m=8, epochs=120, batch_size=4,
                              resume_every=20)
    ref = train_kernel_operator(*data, cfg=kc)
    path = resume_path(tmp_path / "kop")

    def stop_at_100(rec):
        if rec["epoch"] == 100:
            raise Stop

    with pytest.raises(Stop):
        train_kernel_operator(*data, cfg=kc, resume=path, progress=stop_at_100)
    state = load_resume(path, templates={}, identity={
        "kernel_op": {k: v for k, v in vars(kc).items() if k != "resume_every"},
        "inputs": digest(*data)})
    assert state[1]["epoch"] == 100  # saved after epoch index 99
    with pytest.raises(UserError, match="kernel_op.seed=0.*kernel_op.seed=1"):
        train_kernel_operator(*data, cfg=replace(kc, seed=1), resume=path)
    seen = []
    got = train_kernel_operator(*data, cfg=kc, resume=path, log=seen.append)
    assert seen == [f"resumed from epoch 100 of 120 ({path})"]
    assert got.history == ref.history and [h["epoch"] for h in got.history] == [0, 50, 100, 119]
    assert _same(got.params, ref.params)


def test_a_dagger_work_folder_of_another_run_is_refused(tmp_path):
    from rdjax.learn.dagger import _open_work

    work, log = tmp_path / ".dg.resume", []
    (work / "rounds" / "1").mkdir(parents=True)  # no record: not trusted, started afresh
    _open_work(work, {"dagger": {"lr": 1e-4}}, log.append)
    assert not (work / "rounds").exists() and (work / "work.json").is_file() and log == []
    (work / "rounds" / "1").mkdir(parents=True)
    (work / "rounds" / "1" / "round.json").write_text("{}")
    _open_work(work, {"dagger": {"lr": 1e-4}}, log.append)
    assert log == [f"resumed from {work}: rounds finished [1]"]
    with pytest.raises(UserError, match=r"dagger.lr=0.0001, but this run has dagger.lr=0.001"):
        _open_work(work, {"dagger": {"lr": 1e-3}}, log.append)


@pytest.mark.parametrize("select, kept", [("objective", 5), ("median", 2), ("last", 7)])
def test_select_keeps_the_validation_with_the_lowest_score(ft_problem, monkeypatch, select,
                                                           kept):
    """finetune.select: the network returned is the one validated at the step with the lowest
    objective ("objective"), or with the lowest median E_U among the validations that end every
    loop stabilised ("median": step 3 has the lowest median but a loop at norm u(T) 0.5), or
    the final step's whatever its scores ("last")."""
    import importlib

    ft = importlib.import_module("rdjax.learn.finetune")
    obj = importlib.import_module("rdjax.learn.finetune_objective")
    _surrogate_objective(monkeypatch, ft, obj)
    objective = [9.0, 8.0, 7.0, 6.0, 5.0, 1.0, 2.0, 3.0]
    medians = [9.0, 5.0, 2.0, 1.0, 4.0, 6.0, 7.0, 8.0]
    l2T_max = [1e-3, 1e-3, 1e-3, 0.5, 1e-3, 1e-3, 1e-3, 1e-3]
    calls = iter(range(8))

    def make_validator(ld, va, *, sim, fc, sup_val):
        def validate(net):
            k = next(calls)
            e = np.array([medians[k] - 1, medians[k], medians[k] + 1])
            return objective[k], {"E_U": e, "track": e, "tail": e,
                                  "l2T": np.array([0.0, l2T_max[k], 0.0])}
        return validate

    monkeypatch.setattr(ft, "make_validator", make_validator)
    ld, tr, va, sim, fc = ft_problem
    seen = []
    best, hist, _ = finetune(ld, tr, va, sim=sim, fc=replace(fc, select=select),
                             on_eval=lambda rec, net: seen.append(net))
    assert [h["val_E_U_median"] for h in hist] == medians
    assert _same(best, seen[kept])
    assert not _same(best, seen[5 if kept == 2 else 2])


def test_choose_first_weight_takes_the_lowest_median_among_the_stabilising(ft_problem,
                                                                          monkeypatch):
    """choose_first_weight: one graph per factor c (model.first_weight = c x the model's own),
    every one run on the same loops with the network given; the c with the lowest median E_U
    among those that stabilise every loop wins (c = 0.5 has a lower median but a loop at norm
    u(T) 0.5), and where none stabilises every loop, the lowest median of all."""
    import importlib
    from types import SimpleNamespace

    from rdjax.learn.finetune import choose_first_weight

    cases = importlib.import_module("rdjax.eval.cases")
    ld, _, (lams, u0s), sim, _ = ft_problem
    w0 = ld.config.model.first_weight
    table = {"c0": ([3.0, 2.0, 4.0], 1e-3), "c1": ([2.0, 1.5, 3.0], 1e-3),
             "c2": ([1.0, 1.0, 1.0], 0.5)}  # c = 1, 0.9, 0.5
    seen = {}

    def fake(lams_, u0s_, *, cfg, controllers, params, **kw):
        for nm, (ctrl, _every) in controllers.items():
            seen[nm] = (ctrl, params[nm]["net"])
        return {nm: SimpleNamespace(E_U=np.array(e), E_u=np.array(e),
                                    l2T=np.array([1e-6, l2, 1e-6]))
                for nm, (e, l2) in table.items()}, None

    monkeypatch.setattr(cases, "evaluate_cases", fake)
    net = ld.params["net"]
    w, rows = choose_first_weight(ld, net, lams, u0s, sim, [1.0, 0.9, 0.5])
    assert w == pytest.approx(0.9 * w0)
    assert [r["E_U_median"] for r in rows] == [3.0, 2.0, 1.0]
    assert [r["stabilises_all"] for r in rows] == [True, True, False]
    assert all(n is net for _, n in seen.values())  # the network given, under each graph
    assert seen["c1"][0].graphdef != seen["c0"][0].graphdef  # another first_weight
    table["c0"], table["c1"] = ([3.0, 2.0, 4.0], 0.5), ([2.0, 1.5, 3.0], 0.5)
    w, _ = choose_first_weight(ld, net, lams, u0s, sim, [1.0, 0.9, 0.5])
    assert w == pytest.approx(0.5 * w0)
    with pytest.raises(UserError, match="positive numbers"):
        choose_first_weight(ld, net, lams, u0s, sim, [1.0, -1.0])


def test_choose_model_takes_the_lowest_median_among_the_stabilising(ft_problem, monkeypatch):
    """choose_model: each model its own controller on the same loops; the lowest median E_U
    among the models that stabilise every loop wins (a lower median with a loop at norm u(T)
    0.5 does not; a non-finite E_U counts as the worst; a tie goes to the first), a row per
    model in their order; where none stabilises every loop, the lowest median of all."""
    import importlib
    from types import SimpleNamespace

    from rdjax.learn.finetune import choose_model

    cases = importlib.import_module("rdjax.eval.cases")
    ld, _, (lams, u0s), sim, _ = ft_problem
    nan = float("nan")
    table = {"m0": ([3.0, 2.0, 4.0], 1e-3), "m1": ([1.0, 1.0, 1.0], 0.5),
             "m2": ([nan, nan, 0.5], 1e-3), "m3": ([2.0, 1.5, 3.0], 1e-3),
             "m4": ([1.5, 2.0, 1.0], 1e-3)}
    seen = {}

    def fake(lams_, u0s_, *, cfg, controllers, params, **kw):
        seen.update(params)
        return {nm: SimpleNamespace(E_U=np.array(table[nm][0]), E_u=np.array(table[nm][0]),
                                    l2T=np.array([1e-6, table[nm][1], 1e-6]))
                for nm in controllers}, None

    monkeypatch.setattr(cases, "evaluate_cases", fake)
    lds = [ld] * 5
    i, rows = choose_model(lds, lams, u0s, sim)
    assert i == 4
    assert [r["E_U_median"] for r in rows] == [3.0, 1.0, float("inf"), 2.0, 1.5]
    assert [r["stabilises_all"] for r in rows] == [True, False, True, True, True]
    assert sorted(seen) == [f"m{k}" for k in range(5)] and seen["m2"] is ld.params
    table["m4"] = ([2.0, 1.5, 3.0], 1e-3)  # the same as m3: the first of the two wins
    assert choose_model(lds, lams, u0s, sim)[0] == 3
    for nm in table:
        table[nm] = (table[nm][0], 0.5)
    assert choose_model(lds, lams, u0s, sim)[0] == 1
