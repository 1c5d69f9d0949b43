"""What a CLI command that refuses bad input must print: one `error: ...` line on stderr, no traceback."""
from __future__ import annotations


def one_error_line(capsys, *must_contain: str) -> str:
    """stderr holds exactly one `error: ...` line, no traceback, and it contains each of `must_contain`."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    for s in must_contain:
        assert s in lines[0], (s, lines[0])
    return lines[0]
