"""Usage errors of every `adpdock` command, in-process through deploy.cli.main: exit code 2 and one sentence on
stderr naming what to fix, never a traceback, nothing on stdout. (tests/bus/test_cli.py runs the real entry
point in a child process for the same contract.)"""

from __future__ import annotations

import pytest

from deploy.cli import main

USAGE_ERRORS = [
    (["learn", "nosuch"], "no built-in scenario named 'nosuch'"),
    (["learn"], "the following arguments are required: scenario"),
    (["learn", "paper", "--jsn"], "unrecognized arguments: --jsn"),
    (["fly", "paper"], "invalid choice: 'fly'"),
    (["run", "docking", "--vehicle", "a/b"], "--vehicle: vehicle id 'a/b' must be 1–32 letters"),
    (["run", "docking", "--duration", "-1"], "--duration must be a positive number"),
    (["run", "docking", "--duration", "soon"], "invalid float value: 'soon'"),
    (["run", "nosuch"], "no built-in scenario named 'nosuch'"),
    (["run", "fault-service-kill", "--compose"], "kills or hangs single services, which --compose hosts"),
    (["run", "docking", "--compose", "--netns"], "--compose hosts the flight services in one process, --netns"),
    (["run", "docking", "--mavlink", "udp://localhost"], "--mavlink 'udp://localhost' is not a link; give udpout:"),
    (["run", "docking", "--mavlink", "udpout:127.0.0.1:99999"], "is not a link"),
    (["run", "docking", "--mavlink-passphrase-file", "/etc/hostname"], "add --mavlink as well"),
    (["run", "docking", "--mavlink", "--mavlink-passphrase-file", "/no/such/file"],
     "--mavlink-passphrase-file /no/such/file: cannot read it"),
    (["run", "docking", "--mavlink", "--mavlink-passphrase-file", "/dev/null"], "is empty; write the signing"),
    (["run", "docking", "--vehicles", "0"], "--vehicles must be a whole number from 1 to 16"),
    (["run", "docking", "--vehicles", "2", "--mavlink"], "--mavlink flies one vehicle; drop it or --vehicles"),
    (["run", "docking", "--vehicles", "2", "--vehicle", "x" * 31], "is too long a prefix for 2 vehicles"),
    (["bench", "--only", "speed"], "--only speed is no section; choose from learning_vs_noise"),
    (["bench", "--render", "/no/such.json"], "--render /no/such.json: cannot read it as JSON"),
    (["bench", "--render", "/etc/hostname"], "cannot read it as JSON"),
    (["montecarlo", "docking", "--runs", "0"], "--runs must be a positive whole number"),
    (["montecarlo", "fault-service-kill"], "needs the services on the bus; campaign it with --bus"),
    (["montecarlo", "docking", "--noise-scale", "2", "1"], "--noise-scale LO HI needs 0 <= LO <= HI"),
    (["montecarlo", "nosuch"], "no built-in scenario named 'nosuch'"),
    (["montecarlo"], "give a scenario to campaign, or --resume CAMPAIGN_DIR"),
    (["montecarlo", "docking", "--cluster", "localhost:8786"], "must be a Dask scheduler's address, tcp://HOST:PORT"),
    (["montecarlo", "docking", "--cluster", "tcp://127.0.0.1:8786", "--workers", "2"],
     "--workers sizes the embedded cluster; a --cluster has its own workers"),
    (["montecarlo", "--resume", "/tmp", "docking"], "--resume finishes the campaign its folder plans; drop a scenario"),
    (["montecarlo", "--resume", "/etc"], "/etc holds no plan.json: give a folder that adpdock montecarlo wrote"),
    (["montecarlo", "--resume", "/tmp", "--disperse", "wide"], "--resume finishes the campaign its folder plans; "
                                                               "drop --disperse"),
    (["montecarlo", "docking", "--disperse", "wide", "--position-sigma", "1"], "--disperse wide draws the start"),
    (["faults", "paper-gains"], "declares no [[expect]]"),
]


@pytest.mark.parametrize(("args", "message"), USAGE_ERRORS)
def test_a_usage_error_exits_2_in_one_sentence(args, message, capsys):
    try:
        code = main(args)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2, err
    assert out == "" and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
