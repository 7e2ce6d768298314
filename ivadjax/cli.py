"""The ``ivadjax`` command line: ``demo``, ``eval``, ``bench``.

Every run reads its parameters from gin (the shipped default config, then the
user's ``--gin`` files and ``--gin-param`` bindings) and saves the operative config
beside its results. Errors in arguments or inputs print one line and exit with
status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import os
import runpy
import sys

__all__ = ["main"]


def _add_gin(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gin", action="append", default=[], metavar="FILE",
                   help="gin config file (repeatable), parsed after the shipped default")
    p.add_argument("--gin-param", action="append", default=[], metavar="BINDING",
                   help="gin binding such as 'run_demo.num_train = 48' (repeatable)")


def _save_operative(out_dir: str) -> None:
    import gin

    with open(os.path.join(out_dir, "operative_config.gin"), "w") as f:
        f.write(gin.operative_config_str())


def _cmd_demo(args) -> int:
    from ivadjax import _config

    # --seed and --quick are gin bindings too, so that the saved operative config
    # reproduces the run (and 'run_demo.seed = S' from a gin file works without them).
    flags = ([f"run_demo.seed = {args.seed}"] if args.seed is not None else []) \
        + (["run_demo.quick = True"] if args.quick else [])
    _config.parse([_config.default_config("demo"), *args.gin], [*args.gin_param, *flags])
    _config.run_demo(args.out)
    _save_operative(args.out)
    print(f"results written to {args.out}/ (metrics.json, table.md, plots/, detector/, "
          "expert_outputs/, operative_config.gin)")
    return 0


def _cmd_eval_folder(args) -> int:
    import json

    from ivadjax.eval import evaluate_image_folder

    weights = None if args.weights in ("none", "random") else args.weights
    metrics = evaluate_image_folder(args.root, args.out, backbone=args.backbone,
                                    weights=weights, k=args.k, top_images=args.top_images,
                                    refine=args.refine, mode=args.mode,
                                    coreset_ratio=args.coreset_ratio, seed=args.seed)
    print(json.dumps({k: v for k, v in metrics.items() if not isinstance(v, (dict, list))},
                     indent=2))
    return 0


def _find_benchmarks() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    for cand in (os.path.join(os.getcwd(), "benchmarks"),
                 os.path.join(os.path.dirname(here), "benchmarks")):
        if os.path.isdir(cand):
            return cand
    raise ValueError("benchmarks/ not found: run `ivadjax bench` from a source checkout")


def _cmd_bench(args) -> int:
    folder = _find_benchmarks()
    names = sorted(f[:-3] for f in os.listdir(folder) if f.endswith(".py")
                   and not f.startswith("_"))
    if args.name not in names:
        raise ValueError(f"unknown benchmark {args.name!r}; choose from {names}")
    sys.argv = [os.path.join(folder, f"{args.name}.py"), *args.rest]
    runpy.run_path(sys.argv[0], run_name="__main__")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ivadjax", description="Anomaly detection for robot "
                                "task executions: experts, fusion, evaluation.")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="simulate tasks, fit the experts, evaluate, write results")
    d.add_argument("--quick", action="store_true",
                   help="fewer training and test episodes and a smaller backbone input")
    d.add_argument("--seed", type=int, default=None, help="seed (default: the config's, 0)")
    d.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    _add_gin(d)
    d.set_defaults(func=_cmd_demo)

    e = sub.add_parser("eval", help="evaluate an expert on data")
    esub = e.add_subparsers(dest="what", required=True)
    f = esub.add_parser("folder", help="visual k-NN expert on an MVTec-AD style folder "
                        "(train/good, test/<defect>, ground_truth/<defect>)")
    f.add_argument("root")
    f.add_argument("--out", required=True)
    f.add_argument("--backbone", default="mobilenet_v2")
    f.add_argument("--weights", default="imagenet",
                   help="'imagenet', a .pth/.safetensors path, or 'none' (random init)")
    f.add_argument("--k", type=int, default=10)
    f.add_argument("--top-images", type=int, default=10)
    f.add_argument("--refine", type=int, default=3)
    f.add_argument("--mode", default="two_stage", choices=["two_stage", "patchcore"])
    f.add_argument("--coreset-ratio", type=float, default=None)
    f.add_argument("--seed", type=int, default=0)
    f.set_defaults(func=_cmd_eval_folder)

    b = sub.add_parser("bench", help="run a benchmark script from benchmarks/")
    b.add_argument("name")
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the benchmark")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileNotFoundError, NotADirectoryError) as err:
        print(f"ivadjax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
