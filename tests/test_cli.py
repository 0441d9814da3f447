"""The `msecnet` command itself (msecnet/cli.py): what every subcommand shares."""
from msecnet.cli import main


def test_errors_name_the_full_subcommand(tmp_path, capsys):
    # a nested command's error names it whole, as argparse does for its own errors
    assert main(["data", "download-pcpnet", str(tmp_path / "pcp"), "--zip", str(tmp_path / "none.zip")]) == 2
    assert capsys.readouterr().err.startswith("msecnet data download-pcpnet: error: ")
    assert main(["evaluate", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err.startswith("msecnet evaluate: error: ")
