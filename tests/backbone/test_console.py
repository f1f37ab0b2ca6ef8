"""Quiet by default: throttled plain progress off a terminal, one line per log event."""

import logging
import sys

from pipeline import console


def _lines(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "dwell.progress"]


def test_line_progress_is_silent_for_a_short_loop_and_throttled_for_a_long_one(monkeypatch, caplog):
    caplog.set_level(logging.INFO)
    clock = iter(range(0, 1000, 10))  # each reading of the clock advances 10 s
    monkeypatch.setattr(console.time, "monotonic", lambda: next(clock))
    assert list(console.LineProgress(range(3), desc="quick", interval=1e9)) == [0, 1, 2]
    assert _lines(caplog) == []
    bar = console.LineProgress(total=5, desc="render", unit="frame", interval=25.0)
    with bar:
        for _ in range(5):
            bar.update(1)
    assert _lines(caplog) == ["render: 3/5 frame (60 %), 30 s", "render: 5/5 frame (100 %), 60 s, done"]


def test_progress_is_a_bar_only_on_a_terminal(monkeypatch):
    monkeypatch.setattr(console, "interactive", lambda: False)
    assert isinstance(console.progress("s")(range(2)), console.LineProgress)
    monkeypatch.setattr(console, "interactive", lambda: True)
    assert type(console.progress("s")(range(2), disable=True)).__name__ == "tqdm"


def test_a_library_handler_prints_nothing_the_root_prints_and_third_party_info_is_dropped(capsys):
    console.install()
    root = logging.getLogger()
    handler = logging.StreamHandler()
    handler.addFilter(console.QuietFilter())
    root.addHandler(handler)
    try:
        lib = logging.getLogger("some_library_created_after_install")
        own = logging.StreamHandler()  # what Lightning does on import
        lib.addHandler(own)
        lib.setLevel(logging.INFO)
        lib.info("advert")
        lib.warning("a real warning")
        logging.getLogger("dwell.stage").warning("ours")
        assert capsys.readouterr().err.splitlines() == ["a real warning", "ours"]
        console.set_verbose(True)
        lib.info("now shown")
        assert capsys.readouterr().err.splitlines() == ["now shown"]
    finally:
        console.set_verbose(False)
        root.removeHandler(handler)
        logging.setLoggerClass(logging.Logger)


def test_quiet_import_silences_a_banner_written_below_sys_stdout(tmp_path, monkeypatch, capfd):
    banner = "import os\nos.write(1, b'banner\\n')\nos.write(2, b'b2\\n')\nVALUE = 3\n"
    (tmp_path / "dwell_banner_module.py").write_text(banner)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "dwell_banner_module", raising=False)
    assert console.quiet_import("dwell_banner_module").VALUE == 3
    print("after")
    assert capfd.readouterr() == ("after\n", "")
