"""The learning-loop commands: paint, collect, serve, train, evaluate, crossval (the data
comes in by :mod:`.imports`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import PARAMETERS
from .options import (
    DATA_DIR_HELP,
    OptionError,
    add_backbone_options,
    add_cache_option,
    backbone_settings,
    check_writable,
    data_preprocessing,
    warn,
)

if TYPE_CHECKING:
    from ..learn.training import TrainConfig


def add_cross_image(parser: argparse.ArgumentParser) -> None:
    """``--cross-image SHARE``, of ``collect`` and ``serve``."""
    from ..learn.sampling import DEFAULT_CROSS_SHARE

    parser.add_argument("--cross-image", type=float, default=DEFAULT_CROSS_SHARE,
                        metavar="SHARE", help="share of the pairs shown that compare a patch "
                        "of one image with a patch of another, objects without the "
                        "affordance included (0 = every pair within one image; default: "
                        "%(default)s)")


def add_active_sampler(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """The active sampler's options, of ``collect`` and ``crossval`` (so a cross-validation
    can rank the settings a collection would run with); :func:`active_sampler_options`
    reads them."""
    from ..learn.sampling import (
        DEFAULT_OBJECTNESS_RATIO,
        DEFAULT_ONLINE_LR,
        DEFAULT_ONLINE_STEPS,
        DEFAULT_POOL_SIZE,
        DEFAULT_REGIME_WEIGHTS,
    )

    act = parser.add_argument_group("active sampler")
    act.add_argument("--pool-size", type=int, default=DEFAULT_POOL_SIZE,
                     help="candidate pairs per query (default: %(default)s)")
    act.add_argument("--regimes", default=",".join(f"{w:g}" for w in DEFAULT_REGIME_WEIGHTS),
                     metavar="HH,HM,HB", help="weights of the high-vs-high, high-vs-mid and "
                     "high-vs-background regimes (default: %(default)s)")
    act.add_argument("--objectness-ratio", type=float, default=DEFAULT_OBJECTNESS_RATIO,
                     help="object patches: attention above this x the image mean "
                          "(default: %(default)s)")
    act.add_argument("--online-steps", type=int, default=DEFAULT_ONLINE_STEPS,
                     help="online head Adam steps per answer (default: %(default)s)")
    act.add_argument("--online-lr", type=float, default=DEFAULT_ONLINE_LR,
                     help="online head learning rate (default: %(default)s)")
    return act


def active_sampler_options(args: argparse.Namespace) -> dict:
    """The :class:`~..learn.collect.CollectOptions` fields of :func:`add_active_sampler`'s
    options (which that class checks when made); ``--regimes`` that are not numbers are a
    CollectError."""
    from ..learn.collect import CollectError

    try:
        weights = tuple(float(w) for w in args.regimes.split(","))
    except ValueError:
        raise CollectError(f"--regimes {args.regimes!r} is not HH,HM,HB numbers") from None
    return {"pool_size": args.pool_size, "weights": weights,
            "objectness_ratio": args.objectness_ratio, "online_steps": args.online_steps,
            "online_lr": args.online_lr}


def add_collect(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..learn.collect import DEFAULT_OVERLAP
    from ..learn.sampling import SAMPLERS

    parser.description = (
        "Show pairs of patches and append each answer to "
        "DATA_DIR/preferences_train.csv; a rater's next session resumes. With "
        "--simulate-from, a simulated rater answers from patch labels (no GUI).")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--rater-id", required=True, metavar="NAME",
                        help="who answers; simulated raters must be sim_*")
    parser.add_argument("--sampler", choices=SAMPLERS, default="active",
                        help="active (paper 3.4) or uniform random pairs (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "eval"), default="train",
                        help="images of the objects in this split (default: %(default)s)")
    parser.add_argument("--pairs", type=int, metavar="N",
                        help="stop after N answers (GUI default: until q; required simulated)")
    parser.add_argument("--seed", type=int, default=0,
                        help="sampler and rater seed (default: %(default)s)")
    add_cross_image(parser)
    sim = parser.add_argument_group("simulated rater")
    sim.add_argument("--simulate-from", type=Path, metavar="LABELS_CSV",
                     help="answer from these patch labels instead of opening the GUI")
    sim.add_argument("--flip", type=float, metavar="P",
                     help="flip each simulated answer with probability P (default: 0)")
    overlap = parser.add_argument_group("inter-rater overlap")
    overlap.add_argument("--overlap-from", metavar="RATER",
                         help="also show pairs this rater answered, spread evenly over the "
                              "--pairs N answers (without --pairs: first)")
    overlap.add_argument("--overlap", type=int, metavar="N",
                         help=f"how many of --overlap-from's pairs (default: {DEFAULT_OVERLAP})")
    act = add_active_sampler(parser)
    act.add_argument("--head", help="start the online head from this head file (default: a "
                                    "fresh linear head)")
    backbone = parser.add_argument_group("backbone")
    add_backbone_options(backbone, defaults, preprocessing_from_data=True)
    add_cache_option(backbone)
    parser.set_defaults(run=run_collect)


def run_collect(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.head import load_head
    from ..learn import collect
    from ..learn.cache import FeatureCache, default_cache_dir
    from ..learn.csvfiles import read_labels
    from ..learn.simulated_rater import SimulatedRater, graspable_grids

    # an option of a mode not asked for would be ignored: said, before any work
    if args.flip is not None and not args.simulate_from:
        raise collect.CollectError("--flip flips simulated answers: it needs --simulate-from")
    if args.overlap is not None and not args.overlap_from:
        raise collect.CollectError("--overlap N needs --overlap-from RATER")
    sampler = active_sampler_options(args)
    data = data_preprocessing(args, defaults)
    options = collect.CollectOptions(
        args.sampler, args.split, args.pairs, args.seed, overlap_from=args.overlap_from,
        overlap=collect.DEFAULT_OVERLAP if args.overlap is None else args.overlap,
        cross_share=args.cross_image, **sampler)
    rater = None
    if args.simulate_from:
        if not args.pairs:
            raise collect.CollectError("--simulate-from needs --pairs N")
        labels = read_labels(args.simulate_from, data.grid, set(data.image_paths()))
        rater = SimulatedRater(graspable_grids(labels, data.grid), args.flip or 0.0, args.seed)
    else:
        from ..gui import check_interactive

        check_interactive()   # before the features are computed
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), backbone_settings(args))
    initial = load_head(args.head) if args.head else None
    session = collect.start_session(data, cache, args.rater_id, options, initial, rater)
    if session.summary.resumed_from:
        print(f"{args.rater_id}: resuming at query_index {session.summary.resumed_from}")
    if rater is not None:
        summary = collect.run(session, rater.answer)
    else:
        from ..gui import show
        from ..gui.collector import CollectorWindow

        window = CollectorWindow(session, data)
        show()
        summary = window.session.summary
    print(f"{args.rater_id}: {summary.describe(rater is not None)} -> {data.preferences_path}")
    if rater is not None and rater.answered:
        print(f"{args.rater_id}: {rater.flipped} of {rater.answered} answers flipped "
              f"({100 * rater.flipped / rater.answered:.1f}%)")
    return 0


def add_serve(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..learn.sampling import SAMPLERS

    parser.description = (
        "Serve the pairwise collector as a web page; print one secret URL per "
        "rater. Every answer is appended to DATA_DIR/preferences_train.csv "
        "(flushed) before the page gets the next pair; raters resume where "
        "they stopped, across restarts.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR")
    parser.add_argument("--raters", required=True, metavar="A,B,...",
                        help="who answers: one URL (and token) each")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default: %(default)s; any other warns)")
    parser.add_argument("--port", type=int, default=8080, help="0 = any free port "
                        "(default: %(default)s)")
    parser.add_argument("--sampler", choices=SAMPLERS, default="active",
                        help="active (paper 3.4) or uniform random pairs (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "eval"), default="train",
                        help="images of the objects in this split (default: %(default)s)")
    parser.add_argument("--target", type=int, metavar="PAIRS",
                        help="answers wanted from each rater (default: no limit)")
    parser.add_argument("--overlap", type=int, default=0, metavar="N",
                        help="show each rater first N pairs other raters answered, for "
                             "agreement (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="sampler seed (each rater's "
                        "is derived from it and the rater id)")
    add_cross_image(parser)
    parser.add_argument("--head", help="start each online head from this head file")
    parser.add_argument("--new-tokens", action="store_true",
                        help="issue new tokens (and URLs) for these raters; old ones stop "
                             "working")
    backbone = parser.add_argument_group("backbone")
    add_backbone_options(backbone, defaults, preprocessing_from_data=True)
    add_cache_option(backbone)
    parser.set_defaults(run=run_serve)


def run_serve(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.head import load_head
    from ..gui import web, web_sessions
    from ..learn import collect
    from ..learn.cache import FeatureCache, default_cache_dir
    from ..learn.overlap import check_counts
    from ..learn.sampling import check_cross_share

    if not 0 <= args.port <= 65535:
        raise OptionError(f"--port {args.port}: not in 0..65535")
    names = web.parse_raters(args.raters)
    check_counts(args.target, args.overlap)   # before tokens are written for the raters
    check_cross_share(args.cross_image)
    data = data_preprocessing(args, defaults)
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), backbone_settings(args))
    initial = load_head(args.head) if args.head else None
    options = collect.CollectOptions(args.sampler, args.split, seed=args.seed,
                                     cross_share=args.cross_image)
    tokens = web.load_tokens(data, names, args.new_tokens)
    collection = web_sessions.open_collection(data, cache, tokens, options, args.target,
                                              args.overlap, initial)
    try:
        web.serve(collection, args.host, args.port,
                  web_sessions.Painting(data, args.mode, args.input_size), warn=warn)
    finally:
        collection.close()
    for name, rater in collection.raters.items():
        print(f"{name}: {collection.answers(rater)} answers -> {data.preferences_path}")
    return 0


def add_paint(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Mark each image's graspable patches; one row per patch goes to "
        "DATA_DIR/affordance_eval_allobjects.csv when you move on. Resumable.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--rater-id", required=True, metavar="NAME",
                        help="whose labels these are (the CSV's rater_id column)")
    parser.add_argument("--split", choices=("train", "eval", "all"), default="all",
                        help="images of these objects (default: %(default)s)")
    parser.add_argument("--mode", choices=("crop", "full"),
                        help="preprocessing whose patch grid is painted (default: recorded in "
                             f"DATA_DIR, else {defaults['mode']})")
    parser.add_argument("--input-size", type=int, help="model input side (default: recorded "
                        f"in DATA_DIR, else {defaults['input_size']})")
    parser.set_defaults(run=run_paint)


def run_paint(args: argparse.Namespace, defaults: dict) -> int:
    from ..gui import check_interactive, show
    from ..gui.painter import PainterWindow
    from ..learn.collect import check_rater_id, split_images

    check_interactive()
    check_rater_id(args.rater_id, simulated=False)
    data = data_preprocessing(args, defaults)
    images = data.image_paths() if args.split == "all" else split_images(data, args.split)
    window = PainterWindow(data, args.rater_id, images, args.mode, args.input_size)
    show()
    print(f"{args.rater_id}: labels in {data.labels_path} (last image {window.image_path})")
    return 0


def add_head_kind(parser: argparse._ActionsContainer, **kwargs: object) -> None:
    """``--head-kind KIND`` (``--kind`` the older name), of ``train`` and ``crossval``."""
    from ..core.head import KINDS

    parser.add_argument("--head-kind", "--kind", dest="kind", choices=KINDS, **kwargs)


def train_config(**fields: object) -> TrainConfig:
    """A TrainConfig of these fields; a value out of range is an OptionError naming the
    option of its field (the options are named as the fields)."""
    from ..learn.training import SettingError, TrainConfig

    try:
        return TrainConfig(**fields)
    except SettingError as exc:
        raise OptionError(f"--{exc.name.replace('_', '-')} {exc.value!r}: must be "
                          f"{exc.rule}") from None


def add_train(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..learn.training import TrainConfig

    base = TrainConfig()
    parser.description = (
        "Bradley-Terry training of a fresh head on DATA_DIR's preferences (Adam, "
        "shuffled pairs, best epoch on held-out pairs); features come from the "
        "feature cache. The head is DATA_DIR's task; into an existing HEAD file it "
        "is added, or replaces that task, the file's other tasks unchanged.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--prefs", type=Path, metavar="CSV",
                        help="preferences CSV (default: DATA_DIR/preferences_train.csv)")
    parser.add_argument("--raters", metavar="A,B", help="only these raters' answers")
    parser.add_argument("--include-eval-objects", action="store_true",
                        help="also train on pairs of eval-split objects (left out by default, "
                             "so the eval split stays held out)")
    add_head_kind(parser, default=base.kind,
                  help="linear or mlp on the patch token (the paper's); neighbour: "
                       "linear on the token and its 3x3 and 5x5 neighbourhood means; "
                       "context: those and its object's terms "
                       "(default: %(default)s)")
    parser.add_argument("--hidden", type=int, default=base.hidden,
                        help="MLP hidden units (default: %(default)s)")
    parser.add_argument("-o", "--output", type=Path,
                        default=Path("results") / "pref_head.safetensors", metavar="HEAD",
                        help="head file to write, or to add the task to (default: "
                             "%(default)s)")
    parser.add_argument("--task", metavar="NAME",
                        help="the task trained (default: the one DATA_DIR records, else "
                             "graspable; a DATA_DIR that records another is refused)")
    parser.add_argument("--epochs", type=int, default=base.epochs,
                        help="passes over the training pairs (default: %(default)s)")
    parser.add_argument("--lr", type=float, default=base.lr,
                        help="Adam learning rate (default: %(default)s)")
    parser.add_argument("--batch-size", type=int, default=base.batch_size,
                        help="pairs per step (default: %(default)s)")
    parser.add_argument("--val-fraction", type=float, default=base.val_fraction,
                        help="held-out fraction of pairs (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=base.seed,
                        help="initialisation, shuffling and split seed (default: %(default)s)")
    parser.add_argument("--weight-decay", type=float, default=base.weight_decay,
                        help="Adam L2 penalty (default: %(default)s, the paper's)")
    add_cache_option(parser)
    add_backbone_options(parser.add_argument_group("backbone"), defaults,
                         preprocessing_from_data=True)
    parser.set_defaults(run=run_train)


def run_train(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.head import add_task, load_heads
    from ..errors import some
    from ..learn.cache import FeatureCache, default_cache_dir
    from ..learn.training import pairs_to_hold_out, train_data_dir

    config = train_config(kind=args.kind, hidden=args.hidden, epochs=args.epochs, lr=args.lr,
                          batch_size=args.batch_size, val_fraction=args.val_fraction,
                          seed=args.seed, weight_decay=args.weight_decay)
    data = data_preprocessing(args, defaults)
    task = data.resolve_task(args.task)
    check_writable("-o", args.output)
    settings = backbone_settings(args)
    if args.output.exists():   # a file the task cannot join fails before the work
        load_heads(args.output).check_fits(task, backbone=settings.spec, mode=args.mode,
                                           input_size=args.input_size, grid=data.grid)
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), settings)
    raters = set(args.raters.split(",")) if args.raters else None
    head, summary = train_data_dir(data, cache, config, raters, args.prefs,
                                   include_eval=args.include_eval_objects, task=task,
                                   warn=warn)
    if summary["eval_pairs_left_out"]:
        objects = summary["eval_objects_left_out"]
        warn(f"left out {summary['eval_pairs_left_out']} pair(s) on {len(objects)} eval "
             f"object(s) ({some(objects)}) so the eval split stays held out; "
             "--include-eval-objects trains on them")
    if not summary["n_val"]:
        need = pairs_to_hold_out(config.val_fraction)
        warn(f"no pair held out of {summary['n_pairs']}: the head is the last epoch's, with "
             "no val accuracy to tell whether it learned anything; "
             + (f"from {need} pairs on, --val-fraction {config.val_fraction:g} holds some out"
                if need else "--val-fraction above 0 holds some out")
             + " (and evaluate on eval objects measures it)")
    heads = add_task(args.output, head)
    val = summary["val_accuracy"]
    epoch = f"best epoch {summary['best_epoch']}/{config.epochs}" if summary["n_val"] else \
        f"{config.epochs} epochs, none held out to choose one"
    print(f"{config.kind} head on {summary['n_pairs']} pairs ({summary['n_val']} held out) of "
          f"{', '.join(summary['raters'])}: {epoch}"
          + (f", val accuracy {val:.3f}, val BT loss {summary['val_loss']:.3f}"
             if val is not None else "")
          + f" -> {args.output} (task {task}; the file's tasks: {', '.join(heads.tasks)})")
    return 0


def add_evaluate(parser: argparse.ArgumentParser, defaults: dict) -> None:
    parser.description = (
        "Pairwise accuracy and BT loss on the preferences; per split score gap, "
        "top-5/10 precision and AUROC on the patch labels (on the images with the "
        "affordance) and the AUROC pooled over every labelled image; inter-rater "
        "agreement. One DATA_DIR per task, each scored with the head file's head of "
        "its task. The backbone and preprocessing are the head's; with an --engine or "
        "--dtype other than the head's training features, both are scored and reported.")
    parser.add_argument("data_dirs", type=Path, nargs="+", metavar="DATA_DIR",
                        help=DATA_DIR_HELP + "; one per task")
    parser.add_argument("--head", type=Path, metavar="HEAD",
                        help="safetensors head file to evaluate (default: the shipped head)")
    parser.add_argument("--task", action="append", metavar="NAME",
                        help="the task of each DATA_DIR, once per DATA_DIR in order (default: "
                             "each one's recorded task, else graspable)")
    parser.add_argument("--json", type=Path, metavar="OUT.json", help="write the report")
    parser.add_argument("--vis", type=Path, metavar="DIR",
                        help="write RGB | baseline | head panels and composite.png (in "
                             "DIR/<task>/ for several tasks)")
    parser.add_argument("--prefs", type=Path, metavar="CSV",
                        help="preferences CSV (default: DATA_DIR/preferences_train.csv; only "
                             "with one DATA_DIR)")
    parser.add_argument("--raters", metavar="A,B", help="only these raters' answers")
    parser.add_argument("--device", default=defaults["device"],
                        help="auto|cpu|cuda[:N] (default: %(default)s)")
    parser.add_argument("--engine", choices=PARAMETERS["engine"].choices,
                        help="backbone engine of the features to score (default: the one the "
                             "head was trained with)")
    parser.add_argument("--dtype", choices=PARAMETERS["dtype"].choices,
                        help="backbone precision (default: the one the head was trained with)")
    add_cache_option(parser)
    parser.set_defaults(run=run_evaluate)


def run_evaluate(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.default_head import BASELINE, head_label, load_setting
    from ..core.pipeline import PipelineSettings
    from ..learn import evaluation
    from ..learn.cache import BackboneSettings, FeatureCache, default_cache_dir
    from ..learn.datadir import DataDir

    check_writable("--json", args.json)
    check_writable("--vis", args.vis, directory=True)
    names = args.task or [None] * len(args.data_dirs)
    if len(names) != len(args.data_dirs):
        raise OptionError(f"--task: give one per DATA_DIR ({len(args.data_dirs)} DATA_DIR(s), "
                          f"{len(names)} --task)")
    if args.prefs and len(args.data_dirs) > 1:
        raise OptionError("--prefs: only with one DATA_DIR")
    if args.head and str(args.head) == BASELINE:
        raise OptionError("--head baseline: evaluate always reports the DINO-norm baseline "
                          "beside a head; give a head file, or none for the shipped head")
    heads = load_setting(str(args.head or ""))
    print(f"head: {head_label(heads.source)}")
    info = heads.info
    plans = {}   # task -> (data, head), every directory checked before any work
    for root, name in zip(args.data_dirs, names, strict=True):
        data = DataDir(root, info.grid)
        data.check_preprocessing(info.mode, info.input_size)
        task = data.resolve_task(name)
        if task in plans:
            raise OptionError(f"{plans[task][0].root} and {root} are both of the task {task!r}")
        plans[task] = (data, heads.head(task))
    raters = set(args.raters.split(",")) if args.raters else None
    # The features asked for first, then (if other) those the head was trained on, so the
    # cost of running it on another engine or precision is in view. Heads from before the
    # engine was recorded were trained on torch.
    trained = heads.head(next(iter(plans))).info.training
    trained_on = (trained.get("engine", "torch"), trained.get("dtype") or defaults["dtype"])
    asked = (args.engine or trained_on[0], args.dtype or trained_on[1])
    runs = {(engine, dtype): {task: evaluation.evaluate_data_dir(
        data, FeatureCache(args.cache_dir or default_cache_dir(data), BackboneSettings(
            info.backbone, dtype, info.mode, info.input_size, args.device, engine)),
        head, args.prefs, raters, settings=PipelineSettings.from_settings(defaults).grasp,
        warn=warn)
        for task, (data, head) in plans.items()}
        for engine, dtype in dict.fromkeys([asked, trained_on])}
    reports = {key: evaluation.tasks_report({task: r.report for task, r in run.items()})
               for key, run in runs.items()}
    results = runs[asked]
    report = reports[asked]
    for (engine, dtype), each in reports.items():
        if len(reports) > 1:
            role = "asked for" if (engine, dtype) == asked else "the head was trained on"
            print(f"== features of engine {engine}, dtype {dtype} ({role})")
        print(evaluation.format_report(each))
    for line in evaluation.check_warnings(report):   # also on stderr, to be seen
        warn(line)
    if args.json:
        if len(reports) > 1:
            report = {**report, "features": {"engine": asked[0], "dtype": asked[1]},
                      "trained_on_features": {"engine": trained_on[0], "dtype": trained_on[1],
                                              "report": reports[trained_on]}}
        print(f"report -> {evaluation.write_json(args.json, report)}")
    if args.vis:
        for task, result in results.items():
            data, head = plans[task]
            out = args.vis if len(results) == 1 else args.vis / task
            written = evaluation.write_panels(
                data, result.splits, result.features, head, out, result.per_image,
                PipelineSettings.from_settings(defaults).grasp, float(defaults["overlay_alpha"]))
            print(f"{len(written)} figures -> {out}")
    return 0


def add_crossval(parser: argparse.ArgumentParser, defaults: dict) -> None:
    from ..learn.crossval import CrossvalPlan

    plan = CrossvalPlan()   # its defaults are the options'
    parser.description = (
        "Object-level k-fold cross-validation of head kinds: each object of DATA_DIR is "
        "scored once per seed by a head trained without it, from simulated answers "
        "(the active sampler, a rater answering from the patch labels) on the other "
        "folds' images only. Prints the mean and 95% interval of each metric, the "
        "paired difference between kinds and a per-category table.")
    parser.add_argument("data_dir", type=Path, metavar="DATA_DIR", help=DATA_DIR_HELP)
    parser.add_argument("--folds", type=int, default=plan.folds, metavar="K",
                        help="object folds (default: %(default)s)")
    parser.add_argument("--seeds", type=int, default=len(plan.seeds), metavar="N",
                        help="repetitions, each with its own folds, sampler, rater and "
                             "training seed (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="the first seed (default: %(default)s)")
    add_head_kind(parser, action="append",
                  help="a head kind to cross-validate; repeat for several, the first is "
                       "the one the others are compared with (default: linear)")
    parser.add_argument("--hidden", type=int, default=plan.train.hidden,
                        help="MLP hidden units of the mlp kind (default: %(default)s)")
    parser.add_argument("--weight-decay", type=float, default=plan.train.weight_decay,
                        help="Adam L2 penalty of every kind's training (default: "
                             "%(default)s, the paper's)")
    parser.add_argument("--pairs", type=int, default=plan.pairs, metavar="N",
                        help="simulated answers per fold (default: %(default)s)")
    parser.add_argument("--flip", type=float, default=plan.flip, metavar="P",
                        help="flip each simulated answer with probability P "
                             "(default: %(default)s)")
    parser.add_argument("--sampler", choices=("active", "random"), default="active",
                        help="the collection's sampler (default: %(default)s)")
    add_cross_image(parser)
    add_active_sampler(parser)
    parser.add_argument("--json", type=Path, metavar="OUT.json",
                        help="write the summary, each fold and every image's metrics")
    backbone = parser.add_argument_group("backbone")
    add_backbone_options(backbone, defaults, preprocessing_from_data=True)
    add_cache_option(backbone)
    parser.set_defaults(run=run_crossval)


def run_crossval(args: argparse.Namespace, defaults: dict) -> int:
    from ..core.pipeline import PipelineSettings
    from ..learn import crossval
    from ..learn.cache import FeatureCache, default_cache_dir
    from ..learn.collect import CollectOptions
    from ..learn.evaluation import write_json
    from ..learn.simulated_rater import RaterError

    check_writable("--json", args.json)
    if args.seeds < 1:
        raise OptionError(f"--seeds {args.seeds}: must be at least 1")
    if not 0 <= args.flip <= 1:
        raise RaterError(f"--flip {args.flip}: must be in [0, 1]")
    train = train_config(hidden=args.hidden, weight_decay=args.weight_decay)
    collect = CollectOptions(sampler=args.sampler, cross_share=args.cross_image,
                             **active_sampler_options(args))
    plan = crossval.CrossvalPlan(
        args.folds, tuple(range(args.seed, args.seed + args.seeds)), args.pairs, args.flip,
        tuple(args.kind or ("linear",)), collect, train)
    data = data_preprocessing(args, defaults)
    cache = FeatureCache(args.cache_dir or default_cache_dir(data), backbone_settings(args))
    result = crossval.crossvalidate(data, cache, plan,
                                    PipelineSettings.from_settings(defaults).grasp, warn=warn)
    print(crossval.format_crossval(result))
    if args.json:
        print(f"report -> {write_json(args.json, result.report())}")
    return 0
