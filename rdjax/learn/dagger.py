"""DAgger for the recurrent models (DeepONet-LSTM, DeepONet-LTI): train on the network's own
closed loops, labelled by backstepping.

Supervised training sees p only along backstepping's trajectories; in closed loop the network
makes its own, and its errors compound (paper config, 2 ms model: E_U median 1.8e-2
teacher-forced on the validation split, 6.8e-2 in closed loop).  For a fixed lam the
backstepping output-feedback law is a causal, linear, time-invariant map T[lam, .] from the
history of p to U (the observer from a zero state plus the kernel law,
``rdjax.numerics.compensator.observer_operator``), so *any* history of p has an exact
expert label, the network's own included.  Each round (Ross, Gordon & Bagnell's dataset
aggregation):

1. run the current network in closed loop on every training (lam, u0) at the evaluation's
   settings (data grid, controller held for ``stride`` samples);
2. label each measured history by U = T[lam, p] and add these sequences to the training set
   (the backstepping sequences and those of every earlier round stay);
3. continue training from the current weights and normaliser (fresh Adam, warm-up and cosine
   decay to ``lr``), selecting on the closed-loop validation score every epoch.

The model with the best closed-loop score over the source and all rounds (the source itself,
as round 0, where no round beats it) is written out as an ordinary rdjax model directory
(``rdjax eval --checkpoint dagger=DIR`` and ``--controller neural --checkpoint DIR`` load it),
with ``dagger.json`` recording the rounds.
Rollouts that run away (non-finite, or max|p| or max|label| beyond ``max_growth`` times that
of the same case under backstepping) are left out of the aggregate and counted.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import Config, DaggerConfig, replace, to_dict
from rdjax.data.sampling import initial_condition, sim_config
from rdjax.data.sequences import (
    ClosedLoopCases,
    Sequences,
    load_closed_loop_cases,
    load_sequences,
    map_chunks,
    subsample,
    target_options,
)
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.eval.metrics import closed_loop_score
from rdjax.eval.validation import make_closed_loop_eval
from rdjax.io import atomic_dir, atomic_save_npz, atomic_write_json, load_json, load_npz
from rdjax.learn.supervised import train_model
from rdjax.models.checkpoint import check_config, find_checkpoint_root, model_dir, read_meta
from rdjax.models.controller import load_neural_controller
from rdjax.models.resume import check_identity, digest, resume_dir
from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.simulate import simulate_with_gains


def _sim(cfg: Config):
    return replace(sim_config(cfg.data), control_every=cfg.train.stride)


def make_rollout(loaded, cfg: Config):
    """Jitted (lams, k1s, g1s, u0s) -> p (n, n_t) of the network's closed loops."""
    sim = _sim(cfg)
    ctrl, params = loaded.controller, loaded.params

    def one(lam, k1, g1, u0):
        return simulate_with_gains(lam, k1, g1, u0, cfg=sim, controller=ctrl, params=params).p

    return jax.jit(jax.vmap(one))


def make_labeller(cfg: Config):
    """Jitted (lams, k1s, g1s, p) -> U = T[lam, p], the backstepping law's output for p.  Its
    own program (one scan per program: see rdjax.eval.cases on the jaxlib CPU hang)."""
    d = cfg.data

    def one(lam, k1, g1, p):
        op = observer_operator(lam, k1, g1, nx=d.nx, n_cheb=d.n_cheb, dt=d.dt_sample)
        return apply_operator(op, p)

    return jax.jit(jax.vmap(one))


def on_policy_sequences(loaded, ts, cfg: Config, dc: DaggerConfig):
    """The network's closed loops on the trajectories' (lam, u0), labelled by backstepping.

    ``ts``: rdjax.data.TrajectorySet.  Returns (Sequences at the controller period, kept mask,
    p at the data period)."""
    u0 = initial_condition(ts.u0_coeffs, ts.x)
    p = map_chunks(make_rollout(loaded, cfg), (ts.lam, ts.k1, ts.g1, u0), dc.chunk)
    bound = dc.max_growth * np.max(np.abs(ts.p), axis=1)
    keep = np.all(np.isfinite(p), axis=1) & (np.max(np.abs(p), axis=1) <= bound)
    if not np.any(keep):
        return None, keep, p
    U = np.full_like(p, np.nan)
    U[keep] = map_chunks(make_labeller(cfg),
                         (ts.lam[keep], ts.k1[keep], ts.g1[keep], p[keep]), dc.chunk)
    # a history far from backstepping's (a network's loop that grew) gets labels far beyond
    # anything backstepping applies; such trajectories are dropped like the divergent ones
    U_bound = dc.max_growth * np.max(np.abs(ts.U), axis=1)
    with np.errstate(invalid="ignore"):
        keep &= np.all(np.isfinite(U), axis=1) & (np.max(np.abs(U), axis=1) <= U_bound)
    if not np.any(keep):
        return None, keep, p
    seq = subsample(ts.lam[keep], p[keep], U[keep], stride=cfg.train.stride,
                    **target_options(cfg.train))
    return Sequences(*seq), keep, p


def _score(loaded, cfg: Config, cases):
    run = make_closed_loop_eval(loaded.controller.graphdef, cfg, loaded.params["norm"],
                                loaded.kind)
    E_U, l2T = run(loaded.params["net"], ClosedLoopCases(*(jnp.asarray(a) for a in cases)))
    return closed_loop_score(E_U, l2T), float(np.median(np.asarray(E_U)))


def dagger(cfg: Config, *, workdir, source, out, dc: DaggerConfig, log=print,
           work=None) -> dict:
    """Run ``dc.rounds`` aggregation rounds from the model in ``source``; write the best model
    (source included) to ``out``, atomically.  Returns the record written as dagger.json.

    The rounds run in ``work`` (default ``rdjax.models.resume.resume_dir(out)``, hidden beside
    ``out``): each round's on-policy sequences are saved once rolled out, its training is
    ``train_model``'s (which resumes from its own latest checkpoint, written at most every
    train.ckpt_seconds) and a finished round is recorded there.  A rerun of a killed run (the
    same settings, source and data: anything else is refused) continues from there, so a kill
    loses at most one rollout phase or one checkpoint interval of one round's training, and
    ends with the model and record of an uninterrupted run.  ``work`` is removed once ``out``
    is written."""
    if dc.rounds < 1 or dc.epochs < 1 or not (dc.lr > 0) or dc.cl_cases < 1:
        raise UserError("rounds, epochs and cl_cases must be >= 1 and lr > 0")
    loaded = load_neural_controller(source, kind="neural")
    root = find_checkpoint_root(source)
    # the new rounds keep the source's targets (train.lead is how it was trained, not data)
    cfg = replace(cfg, train=replace(cfg.train, lead=loaded.config.train.lead))
    check_config(to_dict(loaded.config), cfg, what=f"the model in {source}", resume=False)
    ts = load_split(workdir, cfg, "train")
    base = subsample(ts.lam, ts.p, ts.U, stride=cfg.train.stride, **target_options(cfg.train))
    data = {"val": load_sequences(workdir, cfg, "val"),
            "closed_loop": load_closed_loop_cases(workdir, cfg, dc.cl_cases)}
    rcfg = replace(cfg, train=replace(cfg.train, epochs=dc.epochs, lr=dc.lr, warmup_epochs=1,
                                      cl_val_every=1, cl_val_cases=dc.cl_cases))
    work = resume_dir(out) if work is None else Path(work)
    _open_work(work, _identity(rcfg, dc, loaded, base, data), log)
    score0, eu0 = _score(loaded, cfg, data["closed_loop"])
    record = {"source": str(source), "config": dataclasses.asdict(dc),
              "rounds": [{"round": 0, "cl_score": score0, "cl_E_U_median": eu0}]}
    log(json.dumps(record["rounds"][-1]))
    best = ((score0, eu0), None, 0)
    agg = [base]
    t0 = time.perf_counter()
    for r in range(1, dc.rounds + 1):
        rdir = work / "rounds" / str(r)
        seq, keep, t_roll = _rollouts(loaded, ts, cfg, dc, rdir)
        if seq is not None:
            agg.append(seq)
        mdir = model_dir(rdir, loaded.kind, loaded.loss)
        if (rdir / "round.json").is_file():  # finished by an earlier, interrupted run
            rec = load_json(rdir / "round.json")
            loaded = load_neural_controller(mdir, kind="neural")
        else:
            data["train"] = Sequences(*(np.concatenate(parts) for parts in zip(*agg, strict=True)))
            latest = read_meta(mdir / "checkpoints", "latest") if mdir.is_dir() else None
            if latest is not None:
                log(f"round {r}: resumed from epoch {latest[0]['epoch']} of {dc.epochs}")
            try:
                res = train_model(rcfg, workdir=rdir, kind=loaded.kind, loss=loaded.loss,
                                  data=data, init=(loaded.params["net"], loaded.params["norm"]))
            except UserError as e:
                raise UserError(f"DAgger round {r} stopped ({str(e).split(';')[0]}); nothing "
                                f"written, try a lower --lr") from None
            loaded = load_neural_controller(mdir, kind="neural")
            score, eu = _score(loaded, cfg, data["closed_loop"])
            rec = {"round": r, "cl_score": score, "cl_E_U_median": eu,
                   "rollouts_kept": int(keep.sum()), "rollouts_dropped": int((~keep).sum()),
                   "n_train": int(data["train"].p.shape[0]), "rollout_seconds": t_roll,
                   "train_seconds": res.seconds, "best_epoch_of_round": res.best_epoch}
            atomic_write_json(rdir / "round.json", rec)
        record["rounds"].append(rec)
        log(json.dumps(rec))
        if (rec["cl_score"], rec["cl_E_U_median"]) < best[0]:
            best = ((rec["cl_score"], rec["cl_E_U_median"]), mdir, r)
    with atomic_dir(out) as tmp:
        if best[1] is None:  # no round beat the source: the output is the source itself
            if root.name == "checkpoints":  # a model directory: take all of it
                for item in root.parent.iterdir():
                    copy = shutil.copytree if item.is_dir() else shutil.copy2
                    copy(item, tmp / item.name)
            else:  # a bare folder holding best/ and latest/
                shutil.copytree(root, tmp / "checkpoints")
        else:  # copied, not moved: a kill before the output is in place loses nothing
            for item in best[1].iterdir():
                copy = shutil.copytree if item.is_dir() else shutil.copy2
                copy(item, tmp / item.name)
        record["best_round"] = best[2]
        record["seconds"] = time.perf_counter() - t0
        atomic_write_json(tmp / "dagger.json", record)
    shutil.rmtree(work, ignore_errors=True)
    return record


WORK_FORMAT = "rdjax-dagger-work-1"


def _identity(rcfg: Config, dc: DaggerConfig, loaded, base, data) -> dict:
    """What determines a DAgger run's rounds: the rounds' training settings (but how often they
    checkpoint), the DAgger settings (but how many rounds), the source network and the data."""
    t = {k: v for k, v in to_dict(rcfg.train).items() if k != "ckpt_seconds"}
    return {"train": t, "data": to_dict(rcfg.data), "model": to_dict(loaded.config.model),
            "dagger": {k: v for k, v in dataclasses.asdict(dc).items() if k != "rounds"},
            "inputs": digest(loaded.params, base, data["val"], data["closed_loop"])}


def _open_work(work: Path, ident: dict, log) -> None:
    """Continue in ``work`` where it holds this run's rounds (UserError where it holds another
    run's), else start it afresh."""
    state = work / "work.json"
    if state.is_file():
        stored = load_json(state)
        if stored.get("format") != WORK_FORMAT:
            raise UserError(f"{work} is not an rdjax DAgger work folder; delete it to start "
                            f"afresh")
        check_identity(stored.get("identity", {}), ident, path=work)
        done = sorted(int(d.parent.name) for d in (work / "rounds").glob("*/round.json"))
        log(f"resumed from {work}: rounds finished {done or 'none'}")
        return
    shutil.rmtree(work, ignore_errors=True)  # no record: nothing there can be trusted
    work.mkdir(parents=True)
    atomic_write_json(state, {"format": WORK_FORMAT, "identity": ident})


def _rollouts(loaded, ts, cfg: Config, dc: DaggerConfig, rdir: Path):
    """(on-policy sequences or None, kept mask, seconds) of one round, rolled out and saved in
    ``rdir/rollouts.npz``, or read back from there."""
    path = rdir / "rollouts.npz"
    if path.is_file():
        z = load_npz(path, required=("lam", "p", "U", "keep", "seconds"))
        seq = Sequences(z["lam"], z["p"], z["U"]) if z["keep"].any() else None
        return seq, z["keep"], float(z["seconds"])
    t1 = time.perf_counter()
    seq, keep, _ = on_policy_sequences(loaded, ts, cfg, dc)
    t_roll = time.perf_counter() - t1
    arrays = seq._asdict() if seq is not None else {k: np.zeros((0, 1)) for k in "lam p U".split()}
    atomic_save_npz(path, keep=keep, seconds=np.float64(t_roll), **arrays)
    return seq, keep, t_roll
