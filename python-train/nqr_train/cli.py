"""`nqr-train`: the command line of python-train (simulate, baselines; training comes later)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
from pathlib import Path

from .dataset import DatasetError


def _sim(args: argparse.Namespace) -> int:
    from .sim import config, farm, preview

    if args.action == "preview":
        data = args.data
        if data is None:
            data = Path(tempfile.mkdtemp(prefix="nqr-preview-"))
            cfg = config.preset(args.preset, growers=2, seed=args.seed, seeders=1)
            farm.generate(cfg, data, workers=args.workers, progress=False)
        out = preview.main(Path(data), Path(args.out or "preview.png"), args.pair)
        print(f"wrote {out}")
        return 0
    if args.out is None:
        print("nqr-train sim: --out DIR is required", file=sys.stderr)
        return 2
    overrides = {"growers": args.growers, "seed": args.seed}
    if args.seeders is not None:
        overrides["seeders"] = args.seeders
    if args.captures is not None:
        overrides["captures"] = args.captures
    try:
        overrides.update(config.parse_overrides(args.set))
        cfg = config.preset(args.preset, **overrides)
    except ValueError as e:
        print(f"nqr-train sim: {e}", file=sys.stderr)
        return 2
    summary = farm.generate(cfg, Path(args.out), workers=args.workers, progress=not args.quiet)
    print(json.dumps(summary, indent=2))
    return 0


def _outside(args: argparse.Namespace) -> int:
    from . import outside

    try:
        summary = outside.generate(
            args.out, args.seed, args.growers, *args.grid, workers=args.workers, robots=args.robots
        )
    except (FileExistsError, ValueError) as e:
        print(f"nqr-train outside: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0


def _baseline(args: argparse.Namespace) -> int:
    from . import baseline

    methods = [m for m in args.methods.split(",") if m]
    unknown = sorted(set(methods) - {"ncc", "orb", "sift"})
    if unknown or not methods:
        print(f"nqr-train baseline: unknown method(s) {unknown}; choose from ncc, orb, sift", file=sys.stderr)
        return 2
    baseline.main(args.data, args.json, methods, args.workers, args.max_feature_queries)
    return 0


def _train_matching(args: argparse.Namespace) -> int:
    from . import train_matching

    try:
        model_conf = json.loads(args.model) if args.model else None
    except json.JSONDecodeError as e:
        print(f"nqr-train train-matching: --model is not JSON ({e})", file=sys.stderr)
        return 2
    res = train_matching.main(args.train, args.test, args.steps, args.out, model_conf=model_conf)
    print(json.dumps({k: res[k] for k in ("queries", "candidates", "F16", "F128", "train_seconds")}, indent=2))
    return 0


def _train(args: argparse.Namespace) -> int:
    from . import train

    only = [m for m in args.only.split(",") if m] if args.only else None
    rep = train.main(args.config, args.out, args.farms, only=only, progress=not args.quiet, argv=args.argv)
    print(json.dumps({"models": rep["models"], "total_seconds": rep["total_seconds"]}, indent=2))
    return 0


def _adapt(args: argparse.Namespace) -> int:
    from . import adapt

    if args.labels < 0 or args.rounds < 0:
        print("nqr-train adapt: --labels and --rounds must be 0 or more", file=sys.stderr)
        return 2
    if not 0 < args.max_share <= 1:
        print(f"nqr-train adapt: --max-share {args.max_share}: not in (0, 1]", file=sys.stderr)
        return 2
    conf = adapt.AdaptConf(labels=args.labels, seed_labels=args.seed_labels, rounds=args.rounds,
                           align_steps=args.align_steps, match_steps=args.match_steps, max_share=args.max_share,
                           pairs_from=args.pairs_from, germination_days=tuple(args.germination_days),
                           guard=not args.no_guard)  # fmt: skip
    rep = adapt.main(args.data, args.base, args.models, args.out, conf, progress=not args.quiet,
                     unlabelled=tuple(args.unlabelled))  # fmt: skip
    print(json.dumps({k: rep[k] for k in ("labels", "cut", "matching", "seconds")}, indent=2))
    return 0


def _dims(text: str) -> tuple[int, int]:
    """'8x12' -> (8, 12)."""
    try:
        a, b = text.lower().split("x")
        return int(a), int(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ROWSxCOLS, e.g. 8x12") from None


def _import(args: argparse.Namespace) -> int:
    from . import import_farm

    rep = import_farm.main(args.seeding, args.growing, args.cameras, args.grid, args.bench, args.out, args.copy)
    print(json.dumps(rep, indent=2))
    print(f"next: nqr-tools dataset-info --data {args.out}, then nqr-train label --data {args.out}", file=sys.stderr)
    return 0


def _package(args: argparse.Namespace) -> int:
    from . import package_models

    print(json.dumps(package_models.main(args.models, args.name, args.version, args.out, args.maintainer), indent=2))
    return 0


def _label(args: argparse.Namespace) -> int:
    from . import label
    from .dataset import Farm
    from .evaluate import Models

    farm = Farm.open(args.data)
    models = Models(args.models) if args.models else None
    if models is not None:
        models.check_serves(farm)
    lab = label.Labeller(farm, label.border_of(models, args.border), models)
    try:
        server = label.serve(lab, args.host, args.port)
    except OSError as e:
        print(f"nqr-train label: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 1
    host, port = server.server_address[:2]
    done = lab.labelled()
    print(f"labelling {farm.root}: {len(lab.images)} images, {len(done)} labelled; open http://{host}:{port}/ "
          "(Ctrl-C to stop)", flush=True)  # fmt: skip
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def _any_farm(args: argparse.Namespace) -> int:
    from . import adapt, anyfarm

    labels = [int(x) for x in args.labels.split(",") if x]
    conf = adapt.AdaptConf(rounds=args.rounds, match_steps=args.match_steps, align_steps=args.align_steps,
                           pairs_from=args.pairs_from)  # fmt: skip
    try:
        anyfarm.main(args.models, args.score, args.base, args.base_models, args.adapt_farm, labels, args.out, conf,
                     seed_labels=args.seed_labels, plant_cover=args.plant_cover)  # fmt: skip
    except ValueError as e:
        print(f"nqr-train any-farm: {e}", file=sys.stderr)
        return 2
    print((args.out / "any-farm.md").read_text())
    return 0


def _export(args: argparse.Namespace) -> int:
    from . import export

    provenance = {"checkpoints": str(args.checkpoints)}
    train_json = args.checkpoints / "train.json"
    if train_json.exists():
        provenance["training"] = json.loads(train_json.read_text())
    m = export.export(args.checkpoints, args.out, provenance=provenance, merge=args.merge)
    for e in m["models"]:
        print(f"{e['file']}: {e['flops_per_call'] / 1e6:.1f} MFLOP per call, sha256 {e['sha256'][:12]}")
    print(f"grower FLOPs per bench image: {m['grower_flops_per_bench'] / 1e9:.2f} G")
    print(f"parity: {m['parity']}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from . import evaluate

    modes = tuple(m for m in args.alignment.split(",") if m)
    if not modes or set(modes) - {"nn", "gt"}:
        print(f"nqr-train eval: --alignment takes nn, gt or nn,gt (got {args.alignment!r})", file=sys.stderr)
        return 2
    # The default is read here, so that building the parser does not import evaluate (torch).
    min_aligned = evaluate.MIN_ALIGNED if args.min_aligned is None else args.min_aligned
    if not 0 <= min_aligned <= 1:
        print(f"nqr-train eval: --min-aligned takes a share from 0 to 1 (got {min_aligned})", file=sys.stderr)
        return 2
    res = evaluate.main(args.data, args.models, args.json, args.markdown, args.plot, modes, args.ablation,
                        progress=not args.quiet)  # fmt: skip
    # After the files are written, so that a farm the models do not fit still leaves its figures.
    problems = evaluate.misfits(res, min_aligned)
    for line in problems:
        print(f"nqr-train eval: {line}", file=sys.stderr)
    return 1 if problems else 0


def _seed_plant(args: argparse.Namespace) -> int:
    from . import seedplant

    res = seedplant.measure(args.data, args.models, tuple(args.sigma), progress=not args.quiet)
    print(f"{res['queries']} queries x {res['candidates']} candidates, rafts cut with their labelled grids")
    print("| seeds | plants | top-1 % | top-5 % |\n|---|---|---|---|")
    sides = [k for k in res if ", " in k and k.split(", ")[0] in ("detected seeds", "true seeds")]
    for k in sides:
        s, p = k.split(", ")
        v = res[k]
        print(
            f"| {s} | {p} | " + ("n/a | n/a (no truth on this farm) |" if v is None else f"{v['top1']} | {v['top5']} |")
        )
    for sigma, table in res["sigmas"].items():
        print(
            f"blur {sigma} sub-patches: "
            + "; ".join(f"{k} {'n/a' if v is None else v['top1']}" for k, v in table.items())
        )
    print("the seeder's seed_plant_margin, per query alone: margin: decided % / right % of those")
    for k, v in res.items():
        if isinstance(v, dict) and "margins" in v:
            print(f"{k}: " + "; ".join(f"{m['margin']}: {m['decided']} / {m['right']}" for m in v["margins"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    if res["queries"] == 0:
        print("nqr-train seed-plant: no seeding raft with a labelled match: nothing was scored", file=sys.stderr)
        return 1
    return 0


def _seed_bias(args: argparse.Namespace) -> int:
    from . import operating_point

    res = operating_point.main(args.data, args.models, args.rafts, args.write, progress=not args.quiet,
                               command=shlex.join(["nqr-train", *args.argv]))  # fmt: skip
    print("| pile bias | precision | recall |\n|---|---|---|")
    for r in res["table"]:
        print(f"| {r['pile_bias']:.2f} | {r['precision']:.2f} | {r['recall']:.2f} |")
    c = res["chosen"]
    where = f"written to {args.models / 'manifest.json'}" if args.write else "not written (--write writes it)"
    print(f"chosen: pile_bias {c['pile_bias']} (precision {c['precision']}, recall {c['recall']}); {where}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


PAIRS_FROM = dict(
    choices=["codes", "seed-plant"],
    default="codes",
    help="who picks the first self-training round's pairs: the base codes, or seed-plant matching "
    "(seed detector against soil contrast; later rounds rank by both)",
)


def parser() -> argparse.ArgumentParser:
    from .sim.config import PRESETS

    p = argparse.ArgumentParser(prog="nqr-train", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="generate a simulated farm, or `sim preview` a contact sheet of one")
    s.add_argument("action", nargs="?", choices=["generate", "preview"], default="generate")
    s.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    s.add_argument("--growers", type=int, default=100)
    s.add_argument("--seeders", type=int, default=None, help="seeder robots (preset default: 1, styled: 4)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--captures", type=int, default=None, help="bench captures per grower (preset default 6)")
    s.add_argument("--out", type=Path, default=None, help="dataset directory (generate) or PNG file (preview)")
    s.add_argument("--data", type=Path, default=None, help="preview: an existing farm (default: a small new one)")
    s.add_argument("--pair", type=int, default=0, help="preview: which matched pair to show")
    s.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a FarmConfig field, e.g. --set moisture_persistence=0.5 (JSON values)",
    )  # fmt: skip
    s.set_defaults(func=_sim)

    o = sub.add_parser("outside", help="a farm from a second renderer that shares no drawing code with `sim`")
    o.add_argument("--growers", type=int, default=100, help="benches, each full (2 x 5 rafts)")
    o.add_argument("--seed", type=int, default=0, help="the rafts and the schedule")
    o.add_argument("--robots", type=int, default=None, help="the tray, crop and cameras (default: --seed)")
    o.add_argument("--grid", type=_dims, default=(8, 12), help="cells of a raft, ROWSxCOLS")
    o.add_argument("--workers", type=int, default=2)
    o.add_argument("--out", type=Path, required=True)
    o.set_defaults(func=_outside)

    b = sub.add_parser("baseline", help="classical ORB / SIFT / NCC matching on a farm")
    b.add_argument("--data", type=Path, required=True)
    b.add_argument("--json", type=Path, default=None)
    b.add_argument("--methods", default="ncc,orb,sift")
    b.add_argument("--workers", type=int, default=2)
    b.add_argument("--max-feature-queries", type=int, default=100, help="queries scored by ORB/SIFT (slow)")
    b.set_defaults(func=_baseline)

    t = sub.add_parser(
        "train-matching", help="train the matching networks on ground-truth-aligned rafts and evaluate them"
    )
    t.add_argument("--train", type=Path, nargs="+", required=True, help="training farm directories")
    t.add_argument("--test", type=Path, required=True, help="evaluation farm (never seen in training)")
    t.add_argument("--steps", type=int, default=1500)
    t.add_argument("--out", type=Path, required=True, help="directory for matching.pt, eval.json, history.json")
    t.add_argument("--model", default=None, help="model overrides as JSON, e.g. '{\"stem_stride\": 2}'")
    t.set_defaults(func=_train_matching)

    tr = sub.add_parser("train", help="train every network from a YAML config (python-train/configs/)")
    tr.add_argument("--config", type=Path, required=True)
    tr.add_argument("--out", type=Path, required=True, help="directory for <model>.pt, logs and train.json")
    tr.add_argument(
        "--farms", type=Path, default=Path.home() / ".cache" / "nqr" / "farms",
        help="where simulated training farms are kept (generated when missing)",
    )  # fmt: skip
    tr.add_argument("--only", default=None, help="comma-separated subset of the config's models")
    tr.add_argument("--quiet", action="store_true", help="no progress bars")
    tr.set_defaults(func=_train)

    ad = sub.add_parser("adapt", help="fit a model set to a new farm: a few labelled images, no hand-matched pairs")
    ad.add_argument("--data", type=Path, required=True, help="the farm (docs/dataset.md); labels optional")
    ad.add_argument("--base", type=Path, required=True, help="the base model set's checkpoints (nqr-train train --out)")
    ad.add_argument("--models", type=Path, default=Path("models"), help="the base model set (manifest.json)")
    ad.add_argument("--out", type=Path, required=True, help="the adapted model set (a copy of --models)")
    ad.add_argument("--labels", type=int, default=0, help="labelled images to fine-tune alignment on (0: none)")
    ad.add_argument(
        "--unlabelled",
        type=Path,
        nargs="+",
        default=[],
        metavar="DIR",
        help="more farms, or earlier batches of this one, whose rafts join the matching's self-training "
        "(no label of theirs is read)",
    )
    ad.add_argument(
        "--seed-labels",
        type=int,
        default=0,
        help="of the labelled seeding images, how many have their seeds labelled (for the seed detector)",
    )
    ad.add_argument(
        "--rounds", type=int, default=6, help="self-training rounds of the matching networks (0: keep the base set's)"
    )
    ad.add_argument("--pairs-from", **PAIRS_FROM)
    ad.add_argument("--align-steps", type=int, default=400)
    ad.add_argument("--match-steps", type=int, default=500, help="training steps per round")
    ad.add_argument(
        "--max-share", type=float, default=0.8, help="share of the aligned seeding rafts paired in the last round"
    )
    ad.add_argument(
        "--germination-days",
        type=float,
        nargs=2,
        default=[7.0, 14.0],
        metavar=("LO", "HI"),
        help="a grow raft's first capture comes LO to HI days after its seeding (the seeder's window)",
    )
    ad.add_argument(
        "--no-guard",
        action="store_true",
        help="ship the fine-tuned alignment networks even where the base ones fit more of the farm's rafts",
    )
    ad.add_argument("--quiet", action="store_true", help="no progress bars")
    ad.set_defaults(func=_adapt)

    im = sub.add_parser("import", help="a farm's own camera folders as a dataset (farm.json, cameras, images)")
    im.add_argument("--seeding", type=Path, required=True, help="one folder per seeder, named after it, of its images")
    im.add_argument("--growing", type=Path, required=True, help="one folder per grower, named after it, of its images")
    im.add_argument("--cameras", type=Path, required=True, help="<robot>.json calibrations (docs/dataset.md)")
    im.add_argument("--grid", type=_dims, required=True, help="cells of a raft, ROWSxCOLS (e.g. 8x12)")
    im.add_argument("--bench", type=_dims, required=True, help="raft slots of a bench, ROWSxCOLS (e.g. 2x5)")
    im.add_argument("--out", type=Path, required=True, help="the dataset directory to write (must not exist)")
    im.add_argument("--copy", action="store_true", help="copy the images instead of linking them")
    im.set_defaults(func=_import)

    pk = sub.add_parser("package", help="a model set as a .deb for every robot (/usr/share/nqr/models-NAME)")
    pk.add_argument("--models", type=Path, required=True, help="the model set (manifest.json)")
    pk.add_argument("--name", required=True, help="the set's name: the package is nqr-models-NAME")
    pk.add_argument("--version", required=True, help="the package version, e.g. 1 or 2026.12.1")
    pk.add_argument("--out", type=Path, default=Path("."), help="directory for the .deb")
    pk.add_argument("--maintainer", default="N-QR developers <nqr@example.invalid>", help="the package's Maintainer")
    pk.set_defaults(func=_package)

    lb = sub.add_parser("label", help="label a farm's images in a browser: four clicks a raft")
    lb.add_argument("--data", type=Path, required=True, help="the farm (docs/dataset.md)")
    lb.add_argument("--models", type=Path, default=None, help="a model set to propose the rafts it finds")
    lb.add_argument(
        "--border",
        type=float,
        default=None,
        help="foam border in cells (default: the model set's, else 0.375)",
    )
    lb.add_argument("--host", default="127.0.0.1", help="address to listen on (default: this machine only)")
    lb.add_argument("--port", type=int, default=8765, help="port (0: any free one)")
    lb.set_defaults(func=_label)

    af = sub.add_parser("any-farm", help="zero-shot and adapted figures on held-out farms (docs/results.md)")
    af.add_argument("--models", type=Path, nargs="*", default=[], help="model sets scored zero-shot")
    af.add_argument("--score", type=Path, nargs="+", required=True, help="scoring farms (the first scores adaptation)")
    af.add_argument("--base", type=Path, default=None, help="checkpoints to adapt (nqr-train train --out)")
    af.add_argument("--base-models", type=Path, default=None, help="the model set of --base")
    af.add_argument("--adapt-farm", type=Path, default=None, help="the farm adapted on (not a scoring farm)")
    af.add_argument("--labels", default="0,10,25,50,100", help="labelled-image counts to adapt with")
    af.add_argument(
        "--seed-labels",
        type=int,
        default=0,
        help="seeding images with their seeds labelled, at most half of each label count",
    )
    af.add_argument(
        "--plant-cover",
        choices=["network", "soil-contrast"],
        default="network",
        help="the growers' plant cover for seed-plant matching (nqr-tools eval --plant-cover)",
    )
    af.add_argument("--rounds", type=int, default=6)
    af.add_argument("--pairs-from", **PAIRS_FROM)
    af.add_argument("--match-steps", type=int, default=500)
    af.add_argument("--align-steps", type=int, default=400)
    af.add_argument("--out", type=Path, required=True)
    af.set_defaults(func=_any_farm)

    ev = sub.add_parser("eval", help="the paper's tables with the exported models on farms they never saw")
    ev.add_argument("--data", type=Path, nargs="+", required=True, help="farm(s); several are scored and pooled")
    ev.add_argument("--models", type=Path, default=Path("models"), help="exported models (manifest.json)")
    ev.add_argument("--json", type=Path, default=None)
    ev.add_argument("--markdown", type=Path, default=None)
    ev.add_argument("--plot", type=Path, default=None, help="PNG: top-1 against bytes sent")
    ev.add_argument("--alignment", default="nn,gt", help="nn (networks), gt (labelled grid) or both")
    ev.add_argument("--ablation", type=Path, default=None, help="ablation.pt from train (Table II's P, F rows)")
    ev.add_argument("--quiet", action="store_true")
    ev.add_argument(
        "--min-aligned", type=float, default=None, metavar="SHARE",
        help="fail (exit 1) when a side of a farm has fewer of its labelled rafts aligned by the networks "
        "(default: MIN_ALIGNED of nqr_train/evaluate.py; 0 turns the check off)",
    )  # fmt: skip
    ev.set_defaults(func=_eval)

    sb = sub.add_parser(
        "seed-bias", help="choose the seed counter's pile bias (recall against precision) on labelled farms"
    )
    sb.add_argument("--data", type=Path, nargs="+", required=True, help="farm(s) apart from the reported ones")
    sb.add_argument("--models", type=Path, default=Path("models"), help="exported models (manifest.json)")
    sb.add_argument("--rafts", type=int, default=60, help="seeding rafts per farm")
    sb.add_argument("--write", action="store_true", help="write the chosen bias into the models' manifest.json")
    sb.add_argument("--json", type=Path, default=None, help="the whole table as JSON")
    sb.add_argument("--quiet", action="store_true")
    sb.set_defaults(func=_seed_bias)

    sp = sub.add_parser("seed-plant", help="seed-plant matching on labelled rafts: which side (seeds, plants) fails")
    sp.add_argument("--data", type=Path, required=True, help="a farm with truth/ (simulated)")
    sp.add_argument("--models", type=Path, default=Path("models"), help="exported models with seeds.onnx, plants.onnx")
    sp.add_argument("--sigma", type=float, nargs="*", default=[], help="other blurs to score too (sub-patches)")
    sp.add_argument("--json", type=Path, default=None)
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(func=_seed_plant)

    e = sub.add_parser("export", help="export trained networks to ONNX with manifest and test vectors")
    e.add_argument("--checkpoints", type=Path, required=True, help="directory of <model>.pt (from train)")
    e.add_argument("--out", type=Path, required=True, help="output directory (e.g. models/)")
    e.add_argument("--merge", action="store_true",
                   help="keep the models of --out's manifest that --checkpoints has no checkpoint for")  # fmt: skip
    e.set_defaults(func=_export)
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]
    for name in ("growers", "seeders", "workers", "captures", "steps", "rafts"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            print(f"nqr-train: --{name} must be at least 1 (got {v})", file=sys.stderr)
            return 2
    try:
        return args.func(args)
    except DatasetError as e:
        print(f"nqr-train: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
