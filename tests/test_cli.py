"""The `msecnet` command itself (msecnet/cli.py): what every subcommand shares."""
import os

import numpy as np

from msecnet.cli import main
from msecnet.io import write_point_cloud


def test_errors_name_the_full_subcommand(tmp_path, capsys):
    # a nested command's error names it whole, as argparse does for its own errors
    assert main(["data", "download-pcpnet", str(tmp_path / "pcp"), "--zip", str(tmp_path / "none.zip")]) == 2
    assert capsys.readouterr().err.startswith("msecnet data download-pcpnet: error: ")
    assert main(["evaluate", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err.startswith("msecnet evaluate: error: ")


def test_predict_refuses_network_options_for_classical_methods(tmp_path, capsys):
    """--precision, --batch-size, --merge and --seed tune the network; with --method pca|jet they
    were accepted and ignored (as --k with msecnet is refused)."""
    source, target = str(tmp_path / "c.xyz"), str(tmp_path / "o.ply")
    write_point_cloud(source, np.random.default_rng(0).normal(size=(100, 3)))
    for option in (["--precision", "bf16"], ["--batch-size", "4"], ["--merge", "mean"], ["--seed", "3"]):
        assert main(["predict", source, "--method", "pca", "-o", target, *option]) == 2
        assert f"{option[0]} only applies to --method msecnet" in capsys.readouterr().err
    assert not os.path.exists(target)
    (tmp_path / "bad.xyz").write_text("not a cloud\n")  # refused before the cloud is read
    assert main(["predict", str(tmp_path / "bad.xyz"), "--method", "jet", "-o", target, "--seed", "1"]) == 2
    assert "--seed only applies to --method msecnet" in capsys.readouterr().err
    assert main(["predict", source, "--method", "pca", "-o", target]) == 0


def test_warnings_and_interrupts_are_one_line(tmp_path, capsys, monkeypatch):
    # warnings printed Python's "file:line: UserWarning:" and the source line; Ctrl-C a traceback
    points = np.random.default_rng(0).normal(size=(100, 3))
    np.savetxt(tmp_path / "rgb.txt", np.concatenate([points, np.full((100, 3), 128)], 1))
    assert main(["orient", str(tmp_path / "rgb.txt"), "-o", str(tmp_path / "o.ply")]) == 2  # no normals in it
    err = capsys.readouterr().err
    assert err.startswith("msecnet orient: warning: ") and "columns 4-6 are not unit vectors" in err
    assert "UserWarning" not in err and "read_point_cloud(" not in err

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr("msecnet.inference.commands.predict_normals", interrupted)
    assert main(["predict", str(tmp_path / "rgb.txt"), "--method", "pca", "-o", str(tmp_path / "p.ply")]) == 130
    assert capsys.readouterr().err.endswith("msecnet predict: interrupted\n")


def test_python_dash_m_and_version():
    import subprocess
    import sys

    import msecnet
    done = subprocess.run([sys.executable, "-m", "msecnet", "--version"], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(msecnet.__file__)))
    assert done.returncode == 0 and done.stdout.strip() == f"msecnet {msecnet.__version__}"


def test_a_file_for_a_folder_and_a_folder_for_a_file_are_named(tmp_path, capsys):
    # they said "no such data folder" (the file exists) and "no shipped weights named 'runs/x'"
    write_point_cloud(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(100, 3)))
    assert main(["evaluate", str(tmp_path / "c.npy")]) == 2
    assert "c.npy is a file; evaluate takes a folder of clouds" in capsys.readouterr().err
    (tmp_path / "run").mkdir()
    assert main(["predict", str(tmp_path / "c.npy"), "--weights", str(tmp_path / "run"), "-o", str(tmp_path / "o.ply")]) == 2
    assert f"--weights {tmp_path / 'run'} is a folder; give a weights file (`msecnet export-weights" in capsys.readouterr().err
