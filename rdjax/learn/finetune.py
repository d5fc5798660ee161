"""Closed-loop fine-tuning of a trained DeepONet-LSTM (or DeepONet-LTI) through the
differentiable simulator.

Starting from a supervised model, the network weights are optimised by backpropagating
through the whole closed loop (plant + observer + neural controller, ``lax.scan`` with the
network stepped inside) over (lam, u0) pairs sampled from the training split:

    L = mean over cases of   w_imit I(E_U)                          (imitation, in closed loop)
                           + w_track int (U - sg(U_obs))^2 dt / int U_bs^2 dt
                                                                    (on-policy expert)
                           + w_tail * log10( int_{T/2}^T ||u||^2 dt / int_0^T ||u_bs||^2 dt
                                             + eps )                (drive the late state to 0;
                                                     the window starts at tail_from T, 1/2 here)
          (or, with tail_ref="bs", w_tail * log10( int_{T/2}^T ||u||^2 / int_{T/2}^T ||u_bs||^2
                                                    + 1 ): no push below backstepping's own
                                                    late state, where E_U would pay for it)
                           + w_effort * int U^2 dt / int U_bs^2 dt  (control effort)
        + mean over training sequences of  w_sup I(E_tf)           (supervised, teacher-forced)

I(E) is E^2 (``imit="sq"``, the default: the mean is led by the worst cases), E
(``"abs"``) or log10 E^2 (``"log"``: the mean of logs is led by the typical case, as a median
is; its gradient is that of E^2 divided by E^2 ln 10, so a w_tail that balances it is about
1 / (E_U^2 ln 10) times the one used with "sq").

E_tf = ||U_nn[p] - U|| / ||U|| is the supervised term: the network fed a recorded backstepping
run's p (the data stage's sequences, as in training), against that run's U.  The closed-loop
terms alone can trade the network's own fit for the loop's behaviour on the cases they
sample; the supervised term keeps that fit (its gradient is a separate program, added to the
closed-loop one before the update).

U_obs = int k1 uhat is what backstepping would apply on the network's own closed loop (its
observer runs driven by the applied U); sg is stop-gradient.  The tracking term is DAgger's
on-policy imitation done through the differentiable scan: it vanishes exactly when the
network applies the backstepping law along its own trajectory (the loop is then the
backstepping loop), and unlike E_U it never compares with a trajectory the network has left.

E_U = ||U_nn - U_bs|| / ||U_bs|| is measured on the network's *own* closed-loop trajectory
(not teacher-forced), so the optimiser sees what the evaluation sees.  The backstepping
reference of each case is computed inside the same jitted step (no gradient).  Memory is
bounded by rematerialising each control period (``simulate_with_gains(..., remat=True)``).

The output uses the training stage's orbax checkpoint format, the network with the best
validation score (``finetune.select``: the objective, or the median E_U) written as both its
best and its latest checkpoint (the weights of the last step are not kept), so a fine-tuned
model loads like any other:
``rdjax simulate --controller neural --checkpoint runs/paper/models/deeponet-lstm-finetuned``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rdjax.config import FinetuneConfig, to_dict
from rdjax.data.sequences import map_chunks
from rdjax.errors import UserError
from rdjax.io import atomic_write_text
from rdjax.learn.finetune_objective import (
    make_loss,
    make_reference,
    make_supervised_loss,
    make_validator,
    selection_score,
    validation_summary,
)
from rdjax.learn.optim import for_finetuning
from rdjax.models.checkpoint import (
    find_checkpoint_root,
    read_meta,
    save_model,
)
from rdjax.models.registry import ModelKind, abstract_split
from rdjax.models.resume import digest, load_resume, save_resume
from rdjax.numerics.simulate import SimConfig

FLOOR_EPS = 1e-7  # per sample: what a mode slower than a raised floor keeps above it


def project_decay_floor(loaded, min_decay: float):
    """``loaded`` (a DeepONet-LTI) with its filter bank's decay floor moved to ``min_decay`` per
    sample (model.lti_min_decay): every mode that already decays faster keeps its pole exactly
    (exp(a_k) is lowered by the change of floor), and every slower one is put on the new floor
    (FLOOR_EPS above it).  The projection of the network onto the constraint "no mode slower
    than the floor"; it changes nothing else."""
    if loaded.kind is not ModelKind.DEEPONET_LTI:
        raise UserError(f"a decay floor applies to a deeponet-lti model, not {loaded.kind.value}")
    out = _with_model(loaded, lti_min_decay=float(min_decay))  # the new floor, checked
    m_old = loaded.config.model.lti_min_decay
    net = jax.tree.map(lambda a: a, loaded.params["net"])  # a new State, the leaves shared
    a = net["bank"]["log_decay"][...]
    rate = jnp.maximum(jnp.exp(a.astype(jnp.float64)) + m_old - out.config.model.lti_min_decay,
                       FLOOR_EPS)
    net["bank"]["log_decay"][...] = jnp.log(rate).astype(a.dtype)
    return replace(out, params={**loaded.params, "net": net})


def cap_forget_gate(loaded, min_decay: float):
    """``loaded`` (a DeepONet-LSTM) with its forget gate capped at exp(-min_decay) per sample
    (model.lstm_min_decay): every cell then forgets at least at that rate, and a loop held
    at a zero rate by saturated forget gates (issue #24) is given a decay.  The weights are
    unchanged; only the cell's ceiling moves."""
    if loaded.kind is not ModelKind.DEEPONET_LSTM:
        raise UserError(f"a forget-gate ceiling applies to a deeponet-lstm model, not "
                        f"{loaded.kind.value}")
    # a new model: with the precise Q(h) - Q(0) too, or the ceiling's decay would stop at
    # the subtraction's floor (MLP.delta)
    return _with_model(loaded, lstm_min_decay=float(min_decay), precise_zero=True)


def set_first_weight(loaded, w: float):
    """``loaded`` (a DeepONet-LSTM or -LTI) reading its first sample p_0 times ``w``
    (model.first_weight), the weights unchanged: fine-tuning then adapts the network to it."""
    if loaded.kind not in (ModelKind.DEEPONET_LSTM, ModelKind.DEEPONET_LTI):
        raise UserError(f"a first-sample weight applies to a model with memory (deeponet-lstm, "
                        f"deeponet-lti), not {loaded.kind.value}")
    return _with_model(loaded, first_weight=float(w))


def rank_closed_loops(ctrls, params, lams, u0s, sim: SimConfig) -> tuple[dict, str]:
    """(rows, lowest): each controller of ``ctrls`` ({name: (controller, every)}, ``params``
    {name: params}) run on the same closed loops (lams, u0s); a row per name with its median /
    p90 E_U, max norm u(T) and whether it stabilises every loop (norm u(T) <= 1e-2), and the
    name of the lowest median among those that stabilise every loop (where none does, among
    all).  The one selection rule of ``choose_first_weight`` and ``choose_model``."""
    from rdjax.eval.cases import evaluate_cases  # eval sits below learn; imported at use
    from rdjax.eval.metrics import summary_stats

    res, _ = evaluate_cases(lams, u0s, cfg=sim, controllers=ctrls, params=params)
    stats = summary_stats({nm: res[nm] for nm in ctrls})
    rows = {nm: {"E_U_median": st["E_U_median"], "E_U_p90": st["E_U_p90"],
                 "l2T_max": st["l2T_max"], "stabilises_all": st["frac_stabilised"] == 1.0}
            for nm, st in stats.items()}
    ok = [nm for nm in rows if rows[nm]["stabilises_all"]] or list(rows)
    return rows, min(ok, key=lambda nm: rows[nm]["E_U_median"])


def choose_first_weight(loaded, net, lams, u0s, sim: SimConfig, factors) -> tuple[float, list]:
    """(W, rows): the first-sample weight c x (``loaded``'s own) for ``net``, c among
    ``factors``, with the lowest median E_U over the closed loops (lams, u0s) among the c that
    stabilise every one of them (``rank_closed_loops``); a row per c with its median / p90
    E_U and max norm u(T).  The weight is a model field (model.first_weight), so each c is a
    graph of its own."""
    if not factors or not all(math.isfinite(c) and c > 0 for c in factors):
        raise UserError(f"the first-weight factors must be positive numbers, got {factors}")
    w0 = loaded.config.model.first_weight
    names = [f"c{i}" for i in range(len(factors))]  # by index: factors may print alike
    ctrls, params = {}, {}
    for nm, c in zip(names, factors, strict=True):
        m = set_first_weight(loaded, w0 * c)
        ctrls[nm] = (m.controller, m.control_every(sim.dt_sample))
        params[nm] = {**loaded.params, "net": net}
    rows, best = rank_closed_loops(ctrls, params, lams, u0s, sim)
    rows = [{"factor": float(c), "first_weight": float(w0 * c), **rows[nm]}
            for nm, c in zip(names, factors, strict=True)]
    return rows[names.index(best)]["first_weight"], rows


def choose_model(loadeds, lams, u0s, sim: SimConfig) -> tuple[int, list]:
    """(i, rows): which of the loaded neural controllers ``loadeds`` has the lowest median E_U
    over the closed loops (lams, u0s) among those that stabilise every one of them
    (``rank_closed_loops``), and a row per model (e.g. the averages of several rounds of
    fine-tuning cycles, each validated on the same split)."""
    names = [f"m{i}" for i in range(len(loadeds))]
    ctrls = {nm: (ld.controller, ld.control_every(sim.dt_sample))
             for nm, ld in zip(names, loadeds, strict=True)}
    params = {nm: ld.params for nm, ld in zip(names, loadeds, strict=True)}
    rows, best = rank_closed_loops(ctrls, params, lams, u0s, sim)
    return names.index(best), [rows[nm] for nm in names]


def _with_model(loaded, **fields):
    """``loaded`` with model config fields changed (checked) and its graph rebuilt to match;
    the parameters are shared."""
    mc = replace(loaded.config.model, **fields)
    graphdef = abstract_split(mc, loaded.kind).graphdef
    return replace(loaded, controller=replace(loaded.controller, graphdef=graphdef),
                   config=replace(loaded.config, model=mc))


def single_mode_cases(lams, coeffs, frac: float, *, decay: float, seed: int = 0):
    """round(frac * N) extra cases (lam, sine coefficients): a random training lam with the
    whole norm of its case's u0 on one mode k, P(k) proportional to k**-decay.

    The loop is linear in u0, so a mixture's error is the sum of its modes' errors, and a mean
    over mixtures can lower it by letting them cancel; single-mode cases (the paper's test
    initial condition sin(pi x) is one) make the objective see each mode on its own."""
    lams, coeffs = np.asarray(lams), np.asarray(coeffs)
    if not (np.isfinite(frac) and frac >= 0):
        raise UserError(f"the single-mode fraction must be a number >= 0, got {frac}")
    n = int(round(frac * lams.shape[0]))
    rng = np.random.default_rng(seed)
    K = coeffs.shape[-1]
    pk = np.arange(1, K + 1, dtype=float) ** -decay
    i = rng.integers(0, lams.shape[0], n)
    k = rng.choice(K, n, p=pk / pk.sum())
    c = np.zeros((n, K))
    sign = rng.choice([-1.0, 1.0], n)
    c[np.arange(n), k] = sign * np.sqrt(np.sum(coeffs[i] ** 2, -1))  # same L2 norm
    return lams[i], c


def scaled_cases(lams, coeffs, scale_max: float, *, seed: int = 0):
    """One more case per (lam, sine coefficients) case: the same lam, its u0 times a factor
    drawn log-uniformly from [1 / scale_max, scale_max].

    The plant and the law are linear in u0, so a controller that is too gives the same
    relative errors at every scale; the DeepONet-LSTM, fitted at the data's scale, loses its
    accuracy away from it and its loop at ten times Table 1's u0
    (docs/results/robustness.md).  Cases at other scales make the objective see that."""
    lams, coeffs = np.asarray(lams), np.asarray(coeffs)
    if not (np.isfinite(scale_max) and scale_max >= 1):
        raise UserError(f"the scale range must be a number >= 1, got {scale_max}")
    rng = np.random.default_rng((seed, 0x5CA1E))  # not single_mode_cases' stream
    f = np.exp(rng.uniform(-np.log(scale_max), np.log(scale_max), lams.shape[0]))
    return lams, coeffs * f[:, None]


class NonFiniteObjective(UserError):
    """The training objective became NaN or infinite: the run stops.  Carries the best network
    so far (on the validation score) and the validation history up to the stop, so that
    the caller can keep them (``rdjax finetune`` writes them, as ``rdjax train`` keeps its last
    good checkpoint)."""

    def __init__(self, msg: str, *, best_net, history: list[dict]):
        super().__init__(msg)
        self.best_net, self.history = best_net, history


def blend(net_a, net_b, alpha: float):
    """(1 - alpha) * a + alpha * b, leaf by leaf (two networks of one structure)."""
    la, lb = jax.tree.structure(net_a), jax.tree.structure(net_b)
    if la != lb or any(x.shape != y.shape for x, y in
                       zip(jax.tree.leaves(net_a), jax.tree.leaves(net_b), strict=True)):
        raise UserError("the two networks differ in structure or shape; they cannot be blended")
    return jax.tree.map(lambda x, y: ((1 - alpha) * x + alpha * y).astype(x.dtype), net_a, net_b)


def average(nets):
    """The uniform average of networks of one structure, leaf by leaf in the leaves' dtype
    (an average of fine-tuning cycle ends: stochastic weight averaging)."""
    if len(nets) < 1:
        raise UserError("nothing to average")
    for n in nets[1:]:
        blend(nets[0], n, 0.0)  # refuses another structure or shape
    return jax.tree.map(lambda *a: (sum(a[1:], a[0]) / len(a)).astype(a[0].dtype), *nets)


def finetune(
    loaded,
    train_cases: tuple[np.ndarray, np.ndarray],
    val_cases: tuple[np.ndarray, np.ndarray],
    *,
    sim: SimConfig,
    fc: FinetuneConfig,
    on_eval=None,
    sup_data=None,
    resume=None,
    log=None,
):
    """Fine-tune ``loaded`` (rdjax.models.controller.LoadedController) on cases (lams (N,nx),
    u0s (N,nx)).

    ``sup_data = (train, val)``, each (lam (N, nx), p (N, n), U (N, n)) recorded backstepping
    sequences at the controller's period, feeds the supervised term (needed when fc.w_sup > 0;
    ``fc.batch`` training sequences per step, the first ``fc.n_val`` (or all) val sequences in
    the validation objective).

    With ``fc.ema`` > 0 the network validated (and so kept as the best) is the moving average
    of the iterates, ema <- fc.ema x ema + (1 - fc.ema) x net after every step, starting from
    the source network; the optimiser itself steps the iterate as before.

    Returns (best_net, history, seconds); ``on_eval(record, net)`` is called at every
    validation (record: step, train objective, val objective, val median E_U, val max l2T,
    and with the supervised term its val median E_tf).  The network kept is the validated one
    with the lowest ``selection_score`` (fc.select: the objective, or the median E_U).

    ``resume``: a resume state's path (rdjax.models.resume): written every
    ``fc.resume_every`` steps (weights, optimiser state, the batch RNG key, the best network
    so far and its score, the history) and, where it exists and belongs to this run (the same
    settings, source network and cases), continued from, with ``log("resumed from step N
    ...")``: a killed run rerun ends with the weights and history of an uninterrupted one.
    The caller deletes it once it has written the result."""
    if fc.w_sup > 0 and sup_data is None:
        raise UserError("w_sup > 0 needs the recorded sequences (sup_data)")
    net, norm = loaded.params["net"], loaded.params["norm"]
    tx = for_finetuning(net, fc)
    opt = tx.init(net)
    lt, ut = (np.asarray(a) for a in train_cases)
    key = jax.random.key(fc.seed)
    st = [np.asarray(a) for a in sup_data[0]] if fc.w_sup > 0 else None
    ident = _identity(loaded, sim, fc, (lt, ut), val_cases, st) if resume else None
    templates = {"net": net, "opt": opt, "key": jax.random.key_data(key), "best": net,
                 "ema": net}
    got = load_resume(resume, templates=templates, identity=ident) if resume else None
    step = _make_step(loaded, sim, fc, tx, norm)
    ref_t = map_chunks(make_reference(sim), (lt, ut), 200)
    validate = make_validator(loaded, val_cases, sim=sim, fc=fc,
                              sup_val=sup_data[1] if fc.w_sup > 0 else None)
    average = _make_average(fc.ema)
    ema = net  # the validated network: the iterates' moving average, or (ema = 0) the iterate
    if got is None:
        v0, aux0 = validate(net)
        history = [{"step": 0, **validation_summary(v0, aux0)}]
        best = (selection_score(history[-1], fc.select), net)
        s0, elapsed = 0, 0.0
        if on_eval:
            on_eval(history[-1], net)
    else:
        trees, rec = got
        net, opt, best = trees["net"], trees["opt"], (rec["best_val"], trees["best"])
        ema = trees["ema"]
        key = jax.random.wrap_key_data(trees["key"])
        history, s0, elapsed = rec["history"], int(rec["step"]), float(rec["seconds"])
        if log:
            log(f"resumed from step {s0} of {fc.steps} ({resume})")

    def save(s, seconds):
        save_resume(resume, trees={"net": net, "opt": opt, "key": jax.random.key_data(key),
                                   "best": best[1], "ema": ema},
                    record={"identity": ident, "step": s, "best_val": best[0],
                            "history": history, "seconds": seconds})

    t0 = time.perf_counter() - elapsed
    if resume and s0 == 0:
        save(0, 0.0)
    for s in range(s0 + 1, fc.steps + 1):
        key, idx, seqs = _draw_batch(key, lt.shape[0], st, fc.batch)
        net, opt, val, _ = step(net, opt, jnp.asarray(lt[idx]), jnp.asarray(ut[idx]),
                                jax.tree.map(lambda a, i=idx: jnp.asarray(a[i]), ref_t), seqs)
        ema = average(ema, net)
        if not np.isfinite(float(val)):
            raise NonFiniteObjective(f"fine-tuning objective is {float(val)} at step {s}",
                                     best_net=best[1], history=history)
        if s % fc.val_every == 0 or s == fc.steps:
            v, aux = validate(ema)
            rec = {"step": s, "train": float(val), **validation_summary(v, aux),
                   "seconds": time.perf_counter() - t0}
            history.append(rec)
            if (score := selection_score(rec, fc.select)) < best[0]:
                best = (score, ema)
            if on_eval:
                on_eval(rec, ema)
        if resume and s % fc.resume_every == 0 and s < fc.steps:
            save(s, time.perf_counter() - t0)
    return best[1], history, time.perf_counter() - t0


def _make_average(decay: float):
    """(ema, net) -> the moving average after one more iterate: decay x ema + (1 - decay) x
    net, leaf by leaf in float32 (decay 0: net itself)."""
    if decay == 0:
        return lambda ema, net: net
    return jax.jit(lambda ema, net: jax.tree.map(
        lambda e, n: (decay * e + (1 - decay) * n).astype(n.dtype), ema, net))


def _identity(loaded, sim: SimConfig, fc: FinetuneConfig, train_cases, val_cases, sup):
    """What determines a fine-tuning run's result (its resume state is kept only for it): the
    settings (but how often the state is saved), the simulator, the source network and every
    case and sequence it sees."""
    return {"finetune": {k: v for k, v in dataclasses.asdict(fc).items() if k != "resume_every"},
            "sim": dataclasses.asdict(sim), "model": to_dict(loaded.config.model),
            "kind": loaded.kind.value, "dt_sample": loaded.dt_sample,
            "inputs": digest(loaded.params, train_cases, val_cases, sup)}


def _make_step(loaded, sim: SimConfig, fc: FinetuneConfig, tx, norm):
    """(net, opt, lams, u0s, refs, seqs) -> (net, opt, objective, aux): one optimiser step on
    the closed-loop objective, plus the supervised term's gradient where fc.w_sup > 0 (the two
    are separate programs, see make_reference, summed before the update)."""
    loss = make_loss(loaded.controller, sim, loaded.control_every(sim.dt_sample), fc)
    grad_cl = jax.jit(jax.value_and_grad(loss, has_aux=True))
    use_sup = fc.w_sup > 0
    if use_sup:
        sup = make_supervised_loss(loaded.controller.graphdef, fc)
        grad_sup = jax.jit(jax.value_and_grad(sup, has_aux=True))

    @jax.jit
    def update(net, opt, g):
        upd, opt = tx.update(g, opt, net)
        return optax.apply_updates(net, upd), opt

    def step(net, opt, lams, u0s, refs, seqs):
        (val, aux), g = grad_cl(net, norm, lams, u0s, refs)
        if use_sup:
            (v_s, _), g_s = grad_sup(net, norm, *seqs)
            val, g = val + v_s, jax.tree.map(jnp.add, g, g_s)
        net, opt = update(net, opt, g)
        return net, opt, val, aux

    return step


def _draw_batch(key, n_cases: int, sup, batch: int):
    """(key, case indices, supervised sequences or None) of one step, drawn without
    replacement (cases first, then sequences: the order the committed runs used)."""
    key, sub = jax.random.split(key)
    idx = np.asarray(jax.random.choice(sub, n_cases, (batch,), replace=False))
    if sup is None:
        return key, idx, None
    key, sub = jax.random.split(key)
    i_s = np.asarray(jax.random.choice(sub, sup[0].shape[0], (batch,), replace=False))
    return key, idx, tuple(jnp.asarray(a[i_s]) for a in sup)


def save_finetuned(src_dir, out_dir, net, history, fc: FinetuneConfig, *,
                   blend_info: dict | None = None, config=None) -> Path:
    """Write ``net`` as an rdjax checkpoint (best and latest) under out_dir/checkpoints,
    carrying the source model's metadata (config, normaliser) plus the fine-tuning record
    (``finetune_history.jsonl``), or with ``blend_info`` the blend's (``blend_history.jsonl``).
    ``config``: the network's own Config where it is not the source's (a projected decay
    floor), stored in its place (and the source's recorded as ``source_model``)."""
    src_root = find_checkpoint_root(src_dir)
    got = read_meta(src_root, "best") or read_meta(src_root, "latest")
    if got is None:
        raise UserError(f"no checkpoint in {src_root}")
    meta, step = got
    meta = dict(meta)
    rec = {"from": str(src_dir), "config": dataclasses.asdict(fc),
           "final": history[-1] if history else None}
    if config is not None:
        rec["source_model"] = meta["config"]["model"]
        meta["config"] = to_dict(config)
    if blend_info is None:
        meta["finetune"] = rec
    else:
        meta["blend"] = {**rec, **blend_info}
    out = Path(out_dir)
    save_model(out, step, net, meta)
    name = "finetune_history.jsonl" if blend_info is None else "blend_history.jsonl"
    atomic_write_text(out / name,
                      "".join(json.dumps(r) + "\n" for r in history))
    return out
