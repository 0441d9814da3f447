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
