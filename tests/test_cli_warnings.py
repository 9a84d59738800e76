"""``btfcompress.cli.main`` formats warnings its own way only while it runs."""

import warnings

from btfcompress.cli import main


def test_main_restores_formatwarning(capsys):
    before = warnings.formatwarning
    assert main(["info", "/nonexistent/x.btfc"]) == 2
    assert warnings.formatwarning is before
    assert capsys.readouterr().err.startswith("btfcompress: error:")
