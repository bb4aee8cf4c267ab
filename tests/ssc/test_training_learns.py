"""The training program learns: the tiny preset on the small synthetic set of test_training.py against the
copy-the-input baseline. Its own file, so that pytest-xdist (whole files per worker) runs it beside the others."""

import json

import numpy as np
from test_trainer import _config

from omega_jax.ssc import data, metrics, trainer


def test_tiny_learns_beyond_copying_the_input(synthetic_dataset, tmp_path):
    """80 steps (20 epochs of the 8-frame split): the loss falls and the validation completion IoU beats the
    occupancy of the scan itself taken as the completed scene. One validation, after the last step."""
    config = _config(synthetic_dataset, tmp_path / "learn", max_steps=80, eval_every=1000, checkpoint_every=1000,
                     log_every=20)
    summary = trainer.fit(config, progress=False)
    rows = [json.loads(line) for line in (config.run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if r["split"] == "train"]
    assert losses[-1] < 0.6 * losses[0]
    session = trainer.open_session(config)
    confusion = np.zeros((20, 20), np.int64)
    for frame in session.frames("valid"):
        sample = data.load_sample(frame, session.label_config, config.data)
        confusion += np.asarray(metrics.ssc_confusion(sample["occupancy"], sample["label"]))  # occupied = class 1
    copy_iou = metrics.ssc_scores(confusion)["iou"]
    assert summary["valid"]["iou"] > copy_iou + 0.1, (summary["valid"]["iou"], copy_iou)
