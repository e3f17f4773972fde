"""Bad arguments end with one line on stderr and exit status 2, for every subcommand (not argparse's usage block)."""

import pytest
from imloc.tools.cli import main


@pytest.mark.parametrize("argv, message", [
    (["eval", "r.txt", "data", "--format", "badname"], "argument --format: invalid choice: 'badname'"),
    (["eval", "r.txt", "data", "--protocol", "nope"], "argument --protocol: invalid choice"),
    (["demo", "--device", "tpu"], "argument --device: invalid choice"),
    (["pack", "data", "--format", "7scenes", "--preset", "micro"], "the following arguments are required: --out"),
    (["localize", "--map", "m.imloc", "photo.jpg"], "the following arguments are required: --models"),
    (["export", "--resolution", "big"], "resolution must be HxW"),
    (["frobnicate"], "invalid choice: 'frobnicate'"),
])
def test_bad_arguments_are_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert err.startswith(f"imloc {argv[0]}: error:" if argv[0] != "frobnicate" else "imloc: error:")
