"""Issue 38: numbers people read — SI units, shares in percent, tables that fit the terminal, no bare
8-digit counts in what `lit inspect` and `lit prune` print (their --json keeps the raw numbers)."""
import json
import os
import re
import subprocess
import sys

import pytest

import lit
from lit import units
from lit.formats.provenance import produced_by


@pytest.mark.parametrize("value, text", [(987, "987"), (1_000, "1.00 K"), (12_845_056, "12.8 M"),
                                         (150_994_944, "151 M"), (999_999, "1.00 M"), (2.5e9, "2.50 G")])
def test_counts_get_si_units(value, text):
    assert units.count(value) == text


def test_sizes_shares_and_names():
    assert units.size(1536) == "1.50 KiB" and units.size(3 << 20) == "3.00 MiB" and units.size(12) == "12 B"
    assert units.percent(0.8142) == "81.4%" and units.change(933_000, 174_000) == "933 K -> 174 K (81.4% removed)"
    name = "hourglasses.0.low2.low2.low2.up1.0.conv1"
    short = units.shorten(name, 20)
    assert len(short) == 20 and short.startswith("hourglas") and short.endswith("up1.0.conv1"[-8:])
    table = units.table(("layer", "n"), [(name, "1")], width=30)
    assert max(len(line) for line in table.splitlines()) <= 30


def _run(*args, columns=100):
    env = {**os.environ, "COLUMNS": str(columns)}
    return subprocess.run([sys.executable, "-m", "lit", *args], capture_output=True, text=True, env=env, timeout=300)


def test_inspect_and_prune_print_no_bare_big_number_and_fit_100_columns(tmp_path):
    inspect = _run("inspect", str(lit.EXAMPLE_MODEL))
    prune = _run("prune", str(lit.EXAMPLE_MODEL), "-o", str(tmp_path / "slim.pt"))
    assert inspect.returncode == prune.returncode == 0, inspect.stderr + prune.stderr
    for out in (inspect.stdout, prune.stdout):
        assert not re.search(r"(?<![\d.e-])\d{7,}(?![\d.])|\d{1,3}(,\d{3}){2,}", out), out[:400]
    assert max(len(line) for line in inspect.stdout.splitlines()) <= 100
    assert "MACs per sample 513 M -> 77.3 M" in prune.stdout
    raw = json.loads(_run("inspect", str(lit.EXAMPLE_MODEL), "--json", "-").stdout)
    assert raw["cost"]["macs"] > 500_000_000  # --json keeps the raw count


def test_a_closed_pipe_is_not_an_error():
    reader = subprocess.Popen([sys.executable, "-m", "lit", "inspect", str(lit.EXAMPLE_MODEL)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    reader.stdout.readline()
    reader.stdout.close()  # what `| head -1` does
    assert reader.wait(timeout=300) == 0 and b"internal error" not in reader.stderr.read()


def test_every_json_document_says_what_produced_it(tmp_path):
    inspected = json.loads(_run("inspect", str(lit.EXAMPLE_MODEL), "--json", "-").stdout)
    pruned = json.loads(_run("prune", str(lit.EXAMPLE_MODEL), "--dry-run", "--json", "-").stdout)
    for document in (inspected, pruned):
        made = document["produced_by"]
        assert made["lit"] == lit.__version__ and made["torch"] and made["onnxruntime"] and "cores" in made["machine"]
        assert made["date"].startswith("20") and "threshold" in made["settings"]
    assert pruned["produced_by"]["settings"]["round_to"] == 8
    assert produced_by({"budget": "50% of the MACs"})["settings"] == {"budget": "50% of the MACs"}


def test_long_work_shows_a_spinner_on_a_terminal_only():
    import io
    import time

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    shown, piped = Terminal(), io.StringIO()
    with units.working("tracing", stream=shown):
        time.sleep(0.5)
    with units.working("tracing", stream=piped):
        time.sleep(0.3)
    assert "tracing" in shown.getvalue() and shown.getvalue().endswith("\r") and piped.getvalue() == ""
