"""Train, score, predict with and export the completion networks (OccMamba, SSC-RS, the baselines).

    python train.py                                   # tiny OccMamba on a freshly written synthetic set
    python train.py --recipe paper --dataset ROOT     # the paper's recipe on SemanticKITTI
    python train.py --run-dir runs/x --resume         # continue a stopped run exactly
    python train.py --run-dir runs/x --eval-only      # score the best checkpoint on the valid split
    python train.py --run-dir runs/x --predict        # write and validate test-split submission files
    python train.py --run-dir runs/x --export m.jax   # serialized inference function (jax.export)
    python train.py --devices 4                       # data-parallel over 4 of the visible devices

``--recipe`` picks the defaults (tiny-synthetic, paper; ``--preset`` is the network's width preset); every other
option overrides them. The package does the work (omega_jax.ssc.trainer); this file only reads the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from omega_jax.runtime import compile_cache, parallel
from omega_jax.ssc import checkpoint, train_step, trainer


@dataclasses.dataclass(frozen=True)
class Args:
    """Train a completion network, or score / predict with / export a checkpoint of one.

    Pick the defaults with --recipe tiny-synthetic (default) or --recipe paper, then override any option."""

    config: Annotated[train_step.TrainConfig, tyro.conf.arg(name="")]
    resume: bool = False
    """continue the run in --run-dir from its last checkpoint"""
    eval_only: bool = False
    """score a checkpoint on --split (default valid) and print the official table"""
    predict: bool = False
    """write --split (default test) predictions in the submission format and validate them"""
    export: Path | None = None
    """serialize the inference function of a checkpoint to this file"""
    checkpoint: Path | None = None
    """checkpoint for --eval-only / --predict / --export (default: the best of --run-dir)"""
    split: str | None = None
    """split for --eval-only (default valid) or --predict (default test): train, valid or test"""
    devices: int | None = None
    """training: data-parallel over this many devices (default: all visible; the batch size must divide by it)"""
    distributed: bool = False
    """several hosts: start jax.distributed (one process per host, coordinator found from the environment)"""
    predictions: Path | None = None
    """folder for --predict (default RUN_DIR/predictions)"""


def _recipe(argv: list[str]) -> tuple[str, list[str]]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--recipe", default="tiny-synthetic", choices=sorted(train_step.RECIPES))
    known, rest = parser.parse_known_args(argv)
    return known.recipe, rest


CHECKPOINT_OPTIONS = ("dataset", "eval_batch_size", "run_dir")  # the training options a checkpoint's modes read


def _check_checkpoint_options(config: train_step.TrainConfig, default: train_step.TrainConfig) -> None:
    """--eval-only, --predict and --export run the checkpoint's network and data crop: a training option given
    with them would be ignored, so it is an error."""
    given = sorted(f.name for f in dataclasses.fields(config)
                   if f.name not in CHECKPOINT_OPTIONS and getattr(config, f.name) != getattr(default, f.name))  # fmt: skip
    if given:
        flags = ", ".join("--" + name.replace("_", "-") for name in given)
        raise SystemExit(f"train.py: {flags} do not apply to a checkpoint (its own settings are used; only "
                         f"--dataset, --eval-batch-size and --run-dir do)")


def main(argv: list[str] | None = None) -> dict:
    recipe, rest = _recipe(sys.argv[1:] if argv is None else argv)
    defaults = train_step.RECIPES[recipe]()
    args = tyro.cli(Args, args=rest, default=Args(config=defaults),
                    description=f"{Args.__doc__}\n\nRecipe: {recipe}.")  # fmt: skip
    config = args.config
    if args.distributed:
        parallel.initialize()
    compile_cache.enable()
    modes = [m for m in ("resume", "eval_only", "predict") if getattr(args, m)] + (["export"] if args.export else [])
    if len(modes) > 1:
        raise SystemExit(f"train.py: choose one of --resume, --eval-only, --predict, --export (got {', '.join(modes)})")
    if not modes or modes == ["resume"]:
        stray = [flag for flag, value in (("--checkpoint", args.checkpoint), ("--split", args.split),
                                          ("--predictions", args.predictions)) if value is not None]  # fmt: skip
        if stray:
            raise SystemExit(f"train.py: {', '.join(stray)} apply to --eval-only / --predict / --export, not to training")
        try:
            devices = trainer.training_mesh(config, args.devices).size
        except ValueError as err:
            raise SystemExit(f"train.py: {err}") from err
        try:
            summary = trainer.fit(config, resume=args.resume, devices=devices)
        except (trainer.NonFiniteLoss, FileExistsError, FileNotFoundError) as err:
            raise SystemExit(f"train.py: {err}") from err
        print(json.dumps({k: summary[k] for k in ("step", "epoch", "best_iou")}))
        return summary
    _check_checkpoint_options(config, defaults)
    path = checkpoint.latest_step_dir(args.checkpoint or config.run_dir)
    # The network and data crop are the checkpoint's; the dataset may be another (e.g. the real one).
    session = trainer.open_session(trainer.checkpoint_config(path, config.dataset, config.eval_batch_size), path)
    if args.eval_only:
        try:
            return trainer.report(session, args.split or "valid")
        except ValueError as err:
            raise SystemExit(f"train.py --eval-only: {err}") from err
    if args.predict:
        out = args.predictions or config.run_dir / "predictions"
        count = trainer.predict_split(session, session.params, session.rest, args.split or "test", out)
        print(f"wrote and validated {count} prediction files in {out}")
        return {"predictions": count}
    trainer.export_predict(session, session.params, session.rest, args.export)
    print(f"exported the inference function of {path} to {args.export}")
    return {"export": str(args.export)}


if __name__ == "__main__":
    main()
