"""`rdjax blend`, `rdjax average` and `rdjax select`: one network from trained models, the
weight blend of two of one lineage (alpha picked on validation), the uniform average of
several (the ends of annealed fine-tuning cycles: stochastic weight averaging), validated with
the fine-tuning objective (rdjax.cli.finetune's options), or the one of several with the
lowest median E_U on the validation split (e.g. the averages of successive rounds)."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from rdjax.cli.common import (
    add_run_args,
    config_of,
    float_list,
    refuse_overwrite,
    split_cases,
    workdir_of,
)
from rdjax.cli.finetune import (
    OBJECTIVE_FLAGS,
    add_objective_args,
    supervised_sequences,
    validation_cases,
)
from rdjax.data.sampling import initial_condition, sim_config
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.eval.controllers import check_fits
from rdjax.io import atomic_dir, atomic_write_json
from rdjax.learn.finetune import (
    average,
    blend,
    choose_first_weight,
    choose_model,
    save_finetuned,
    set_first_weight,
)
from rdjax.learn.finetune_objective import make_validator, validation_summary
from rdjax.models.checkpoint import model_folder, write_model_config
from rdjax.models.controller import load_neural_controller


def _one_lineage(paths) -> list:
    """The models at ``paths``, loaded; refused unless they share the network, the control
    period and the input normaliser (a supervised model and its fine-tuned descendants)."""
    lds = [load_neural_controller(p, kind="neural") for p in paths]
    a = lds[0]
    for p, b in zip(paths[1:], lds[1:], strict=True):
        if (a.config.model, a.stride) != (b.config.model, b.stride):
            raise UserError(f"{paths[0]} and {p} differ in network or control period")
        same_norm = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
                        zip(jax.tree.leaves(a.params["norm"]), jax.tree.leaves(b.params["norm"]),
                            strict=True))
        if not same_norm:
            raise UserError(f"{paths[0]} and {p} have different input normalisers")
    return lds


def _combination_validator(cfg, va, a):
    """(fc, validate): the fine-tuning validation set and objective (cfg.finetune's options)
    for networks of ``a``'s lineage, over the data horizon (``va``: the validation split)."""
    d = cfg.data
    sim = sim_config(d)
    lam_v, u0_v, n_val = validation_cases(cfg.finetune, d, va)
    fc = replace(cfg.finetune, n_val=lam_v.shape[0])
    validate = make_validator(a, (lam_v, np.asarray(initial_condition(u0_v, sim.x))), sim=sim,
                              fc=fc, sup_val=supervised_sequences(a, d, va, n_val)
                              if fc.w_sup > 0 else None)
    return fc, validate


def _write_combination(src, out: Path, net, hist, fc, info: dict, changed=None) -> None:
    """Write ``net`` as a model beside ``src``'s metadata; ``changed``: the loaded model whose
    config it has where that is not ``src``'s (a first-sample weight set)."""
    with atomic_dir(out) as tmp:
        save_finetuned(src, tmp, net, hist, fc, blend_info=info,
                       config=None if changed is None else changed.config)
        if changed is not None:
            write_model_config(tmp, changed.kind, changed.loss, changed.config)
        elif (Path(src) / "config.json").is_file():
            shutil.copy2(Path(src) / "config.json", tmp / "config.json")


def cmd_blend(args) -> None:
    cfg = config_of(args, OBJECTIVE_FLAGS)
    workdir = workdir_of(args, cfg)
    out = Path(args.out)
    refuse_overwrite(out, args.overwrite)
    if not all(0.0 <= a <= 1.0 for a in args.alphas):
        raise UserError(f"--alphas must lie in [0, 1], got {args.alphas}")
    a, b = _one_lineage([args.a, args.b])
    fc, validate = _combination_validator(cfg, load_split(workdir, cfg, "val"), a)
    hist, best = [], None
    for alpha in args.alphas:
        net = blend(a.params["net"], b.params["net"], alpha)
        v, aux = validate(net)
        rec = {"alpha": alpha, **validation_summary(v, aux)}
        hist.append(rec)
        print(json.dumps(rec), file=sys.stderr, flush=True)
        if np.isfinite(v) and (best is None or v < best[0]):
            best = (v, alpha, net)
    if best is None:
        raise UserError("no blend has a finite validation objective")
    _write_combination(args.a, out, best[2], hist, fc,
                       {"a": str(args.a), "b": str(args.b), "alpha": best[1]})
    scores = ", ".join(f"{r['alpha']:g}: {r['val']:.4g}" for r in hist)
    print(f"blend alpha = {best[1]:g} (validation objective {best[0]:.4g}; by alpha "
          f"{scores}); wrote {out}")


def cmd_average(args) -> None:
    cfg = config_of(args, OBJECTIVE_FLAGS)
    workdir = workdir_of(args, cfg)
    out = Path(args.out)
    refuse_overwrite(out, args.overwrite)
    if len(args.models) < 2:
        raise UserError(f"rdjax average needs two models or more, got {len(args.models)}")
    if args.first_weight is not None and args.first_weight_search is not None:
        raise UserError("give --first-weight or --first-weight-search, not both")
    lds = _one_lineage(args.models)
    va = load_split(workdir, cfg, "val")
    fc, validate = _combination_validator(cfg, va, lds[0])
    net = average([ld.params["net"] for ld in lds])
    w, search = args.first_weight, None
    if args.first_weight_search is not None:
        n = _search_n(args, len(va.nu))
        lams, u0s = split_cases(workdir, cfg, "val", n)
        w, search = choose_first_weight(lds[0], net, lams, u0s, sim_config(cfg.data),
                                        args.first_weight_search)
        for r in search:
            print(json.dumps({"first_weight_search": r}), file=sys.stderr, flush=True)
        print(f"first weight {w:.6g} (x {w / lds[0].config.model.first_weight:g}): the lowest "
              f"median E_U on {n} validation loops, " + ", ".join(
                  f"x {r['factor']:g}: {r['E_U_median']:.4g}" for r in search))
    # the average as written: with a first weight W it reads p_0 times W (its own graph)
    weighted = None if w is None else set_first_weight(lds[0], w)
    validate_avg = validate if weighted is None else _combination_validator(cfg, va, weighted)[1]
    hist = []
    for name, member, check in [*((m, ld.params["net"], validate) for m, ld in
                                  zip(args.models, lds, strict=True)),
                                ("average", net, validate_avg)]:
        v, aux = check(member)
        hist.append({"model": str(name), **validation_summary(v, aux)})
        print(json.dumps(hist[-1]), file=sys.stderr, flush=True)
    if not np.isfinite(hist[-1]["val"]):
        raise UserError("the average has no finite validation objective; nothing written")
    info = {"average": [str(m) for m in args.models], "first_weight": w,
            "first_weight_search": search}
    _write_combination(args.models[0], out, net, hist, fc, info, changed=weighted)
    inputs = ", ".join(f"{r['val']:.4g}" for r in hist[:-1])
    print(f"average of {len(lds)} models: validation objective {hist[-1]['val']:.4g}, median "
          f"E_U {hist[-1]['val_E_U_median']:.4g} (the inputs: {inputs}); wrote {out}")


def _search_n(args, n_all: int) -> int:
    """--search-n, checked against the validation split's size (default: all of it)."""
    n = n_all if args.search_n is None else args.search_n
    if not 1 <= n <= n_all:
        raise UserError(f"--search-n must be in 1..{n_all} (the validation split), got {n}")
    return n


def cmd_select(args) -> None:
    cfg = config_of(args)
    workdir = workdir_of(args, cfg)
    out = Path(args.out)
    refuse_overwrite(out, args.overwrite)
    if len(args.models) < 2:
        raise UserError(f"rdjax select needs two models or more, got {len(args.models)}")
    folders = [model_folder(m) for m in args.models]
    same = [m for k, m in enumerate(args.models)
            if folders[k].resolve() in {f.resolve() for f in folders[:k]}]
    if same:
        raise UserError(f"{same[0]} is given twice; name each model once")
    inside = [m for m, f in zip(args.models, folders, strict=True)
              if out.resolve().is_relative_to(f.resolve())]
    if inside:
        raise UserError(f"--out {out} is {inside[0]} or inside it; write the choice elsewhere")
    lds = [load_neural_controller(m, kind="neural") for m in args.models]
    sim = sim_config(cfg.data)
    for m, ld in zip(args.models, lds, strict=True):
        check_fits(m, ld, cfg, sim)
    n = _search_n(args, len(load_split(workdir, cfg, "val").nu))
    lams, u0s = split_cases(workdir, cfg, "val", n)
    i, rows = choose_model(lds, lams, u0s, sim)
    rows = [{"model": str(m), **r} for m, r in zip(args.models, rows, strict=True)]
    for r in rows:
        print(json.dumps({"select": r}), file=sys.stderr, flush=True)
    with atomic_dir(out) as tmp:
        shutil.copytree(folders[i], tmp, dirs_exist_ok=True)
        atomic_write_json(tmp / "selection.json",
                          {"chosen": str(args.models[i]), "validation_loops": n,
                           "rule": "the lowest median E_U among the models that stabilise "
                                   "every loop (norm u(T) <= 1e-2); where none does, of all",
                           "candidates": rows})
    print(f"selected {args.models[i]}: median E_U {rows[i]['E_U_median']:.4g} on {n} validation "
          "loops (" + ", ".join(f"{r['model']}: {r['E_U_median']:.4g}" for r in rows)
          + f"); wrote {out}")


def _add_models_args(p, search_help: str) -> None:
    """The options `rdjax average` and `rdjax select` share: the run's, the models, --search-n,
    --out and --overwrite."""
    add_run_args(p)
    p.add_argument("models", nargs="+", help="model directories (two or more)")
    p.add_argument("--search-n", type=int, default=None, metavar="N", help=search_help)
    p.add_argument("--out", required=True, help="output model directory")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "blend",
        help="the weight blend (1 - alpha) A + alpha B of two models, alpha picked on validation",
        description=(
            "Two networks of one lineage (same architecture, normaliser and control period, "
            "e.g. a supervised model and a fine-tuned one): evaluate the fine-tuning objective "
            "(the same options as rdjax finetune) on the validation cases for each alpha over "
            "the data horizon, and write the blend with the lowest as an rdjax model "
            "directory (blend_history.jsonl: every alpha's validation record)."
        ),
    )
    add_run_args(p)
    p.add_argument("--a", required=True, help="model A (alpha = 0)")
    p.add_argument("--b", required=True, help="model B (alpha = 1)")
    p.add_argument("--alphas", type=float_list, default=[i / 10 for i in range(11)],
                   help="comma-separated weights of B in [0, 1] (default 0, 0.1, ..., 1)")
    p.add_argument("--out", required=True, help="output model directory")
    add_objective_args(p)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_blend)

    p = subparsers.add_parser(
        "average",
        help="the uniform weight average of models of one lineage (fine-tuning cycle ends)",
        description=(
            "Networks of one lineage (same architecture, normaliser and control period), "
            "e.g. the ends of fine-tuning cycles run with --set finetune.select=last "
            "--set finetune.lr_end_frac=0, each from the one before (stochastic weight "
            "averaging): write their leaf-by-leaf mean as an rdjax model directory, with "
            "every input's and the average's validation record (the same options as rdjax "
            "finetune) in blend_history.jsonl. The first model gives the metadata."
        ),
    )
    _add_models_args(p, "validation loops for --first-weight-search, evenly spaced (default: "
                        "the whole split)")
    p.add_argument("--first-weight", type=float, default=None, metavar="W",
                   help="the average reads its first sample p_0 times W (stored as its "
                   "first_weight; choose W on the validation split with "
                   "experiments/first_sample.py --split val, or use --first-weight-search)")
    p.add_argument("--first-weight-search", type=float_list, default=None, metavar="C,C,...",
                   help="choose the average's first-sample weight as C x the models' own: the C "
                   "with the lowest median E_U on the validation split among those that "
                   "stabilise every loop (the rows go to the model's record)")
    add_objective_args(p)
    p.set_defaults(func=cmd_average)

    p = subparsers.add_parser(
        "select",
        help="the model with the lowest median E_U on the validation split, copied",
        description=(
            "Neural controllers (e.g. the averages of successive rounds of fine-tuning "
            "cycles): run each on the same validation loops (the whole split, or --search-n "
            "evenly spaced) and copy the one with the lowest median E_U among those that "
            "stabilise every loop (norm u(T) <= 1e-2; where none does, of all) to --out, with "
            "every candidate's row in selection.json."
        ),
    )
    _add_models_args(p, "validation loops, evenly spaced (default: the whole split)")
    p.set_defaults(func=cmd_select)
