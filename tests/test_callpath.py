"""bench.callpath: the control passes from train/main.py to the first step through few files."""

from bench.callpath import main


def test_the_control_path_from_main_to_the_first_step_is_at_most_ten_files(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out.splitlines()
    head = next(line for line in out if line.startswith("control path"))
    files = int(head.split(": ")[1].split(" files")[0])
    calls = [line.split() for line in out[out.index(head) + 1:] if line.startswith("  ") and len(line.split()) == 2]
    assert calls[0] == ["train/main.py", "main"] and calls[-1] == ["train/step.py", "TrainStep.__call__"], calls
    assert files <= 10, out
