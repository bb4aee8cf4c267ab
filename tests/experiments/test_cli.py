"""The command line (``python -m omega_jax.experiments``): a small sweep writes its results files and figures
with a provenance block; bad arguments exit with status 2 and a message naming them."""

import pytest

from omega_jax.experiments import cli, results


def test_a_small_sweep_writes_its_files(tmp_path, capsys):
    out = tmp_path / "sweep"
    rows = cli.main(["sweep", "--out", str(out), "--family.count", "4", "--family.seed", "7", "--sweep",
                     "optimizer.lambda_smooth=1", "--batch", "3", "--pool-size", "2"])
    assert len(rows) == 1 and rows[0]["plans"] == 4 and rows[0]["optimizer.lambda_smooth"] == 1.0
    meta, back = results.read_json(out / "results.json")
    assert meta["commit"] and "sweep" in meta["command"] or meta["args"]
    assert back[0]["success_rate"] == rows[0]["success_rate"]
    assert results.read_csv(out / "results.csv")[0]["status_counts"] == rows[0]["status_counts"]
    assert (out / "sweep_optimizer.lambda_smooth.png").exists() and (out / "clearance.png").exists()
    assert "agr optimizer.lambda_smooth=1.0: success" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["sweep", "--sweep", "optimizer.lambda_smoth=1"], "solver has no field 'lambda_smoth'"),
    (["sweep", "--planners", "rrt"], "--planners ['rrt']"),
    (["sweep", "--set", "clearance"], "--set 'clearance': expected PATH=VALUE"),
    (["sweep", "--family.kind", "recorded"], "--family.path"),
    (["tune", "--held-out.seed", "0", "--held-out.count", "4"], "the held-out problems must differ"),
])
def test_bad_arguments_exit_with_a_message(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
