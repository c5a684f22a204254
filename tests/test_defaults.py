"""The defaults tables of docs/td3bc_pp.md and docs/bear.md are the specification of every flag's
default and its source (paper Table 7 and text, sfujim/TD3_BC, rlkit in rail-berkeley/d4rl_evaluations,
glorgao/TD3BCpp). These tests read the tables and compare them with what a run started with no flags
records in config.json (after the preset and --total-updates are resolved), so a default cannot change
in a script without its table, or in a table without its script."""
import json
import os
import re
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(__file__))
import bear_pp as B  # noqa: E402
import td3bc_pp as T  # noqa: E402
from helpers import write_dataset  # noqa: E402

DOCS = {T: "docs/td3bc_pp.md", B: "docs/bear.md"}
SCRIPTS = {T: "td3bc_pp", B: "bear_pp"}


def cells(line):
    """The cells of one markdown table row (a `\\|` inside a cell is no separator)."""
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def table(doc, header):
    """The rows (as cell lists) of the table in `doc` whose header row starts with `header`."""
    with open(os.path.join(ROOT, doc)) as f:
        lines = f.read().splitlines()
    start = next(i for i, line in enumerate(lines) if cells(line)[:len(header)] == header)
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append(cells(line))
    return rows


def literal(cell):
    """A default cell: `value` (on/off, a number, 1,000,000 or a word) or — (unset unless given)."""
    if cell.startswith("—"):
        return None
    m = re.match(r"`([^`]*)`", cell)
    assert m, f"default cell {cell!r}: write the default as `value` or —"
    value = m.group(1)
    if value in ("on", "off"):
        return value == "on"
    for kind in (int, float):
        try:
            return kind(value.replace(",", ""))
        except ValueError:
            pass
    return value


def documented(module):
    """{dest: (default, source)} from the script's defaults table."""
    out = {}
    for flag, default, source, _ in table(DOCS[module], ["flag", "default", "source", "meaning"]):
        name = re.match(r"`(--[a-z0-9-]+)", flag).group(1)
        dest = name[2:].replace("-", "_")
        assert dest not in out, f"{name} has two rows"
        out[dest] = (literal(default), source)
    return out


def same(a, b):
    """Equal values of the same kind (True is not 1, but 1 is 1.0)."""
    return a == b and isinstance(a, bool) == isinstance(b, bool)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """config.json of a run of each script started with only --dataset and --runs-dir."""
    tmp = tmp_path_factory.mktemp("defaults")
    data = str(write_dataset(tmp / "d.npz", n=100))
    out = {}
    for module in (T, B):
        run = module.open_run(module.parse_args(["--dataset", data, "--runs-dir", str(tmp / "runs")]), SCRIPTS[module])
        with open(os.path.join(run.dir, "config.json")) as f:
            out[module] = json.load(f)
    return out


@pytest.mark.parametrize("module", [T, B], ids=["td3bc_pp", "bear_pp"])
def test_every_flag_has_one_row_with_a_source(module):
    """Pins one row with a source per flag, so no flag's default goes undocumented."""
    table_flags, parser_flags = documented(module), vars(module.parse_args([]))
    assert set(table_flags) == set(parser_flags), (sorted(set(table_flags) ^ set(parser_flags)))
    assert all(source for _, source in table_flags.values())


@pytest.mark.parametrize("module", [T, B], ids=["td3bc_pp", "bear_pp"])
def test_help_shows_every_flags_default(module, capsys):
    """Pins `--help` to name each flag's default: argparse prints it only for a flag with a help text, so a
    flag added without one would leave a user of --help guessing the value it runs with."""
    with pytest.raises(SystemExit):
        module.parse_args(["--help"])
    entries = re.split(r"\n  (?=--)", capsys.readouterr().out.split("options:", 1)[1])[1:]
    assert len(entries) == len(vars(module.parse_args([])))
    assert [e.split()[0] for e in entries if "(default:" not in " ".join(e.split())] == []


@pytest.mark.parametrize("module", [T, B], ids=["td3bc_pp", "bear_pp"])
def test_defaults_equal_the_table(module, recorded):
    """Pins every default a run records to its table's, so a default cannot drift unseen.

    What a run records when given no flag (the preset, alpha / kernel / sigma / lambda_GP and
    --total-updates resolved) is the table's default; — means the parser leaves the flag unset."""
    parser, config = vars(module.parse_args([])), recorded[module]
    given = {"dataset", "runs_dir"}  # the two flags the recorded run was started with
    wrong = {}
    for dest, (default, _) in documented(module).items():
        actual = parser[dest] if default is None or dest in given else config[dest]
        if not same(actual, default):
            wrong[dest] = (default, actual)
    assert not wrong, f"table default != the script's: {wrong}"


def preset_table(doc):
    """{row name: [value per task]} and the task order, from the `| task | walker2d | ...` table."""
    rows = table(doc, ["task"])
    with open(os.path.join(ROOT, doc)) as f:
        header = next(cells(line) for line in f if cells(line)[:1] == ["task"])
    return header[1:], {row[0]: row[1:] for row in rows}


def test_td3bc_preset_paper_is_table_6():
    """Pins --preset paper's alpha and lambda_GP to paper Table 7 (docs/td3bc_pp.md)."""
    tasks, rows = preset_table(DOCS[T])
    assert set(tasks) == set(T.PAPER_PRESETS)
    for i, task in enumerate(tasks):
        assert T.PAPER_PRESETS[task] == (float(rows["α"][i]), float(rows["λ_GP"][i])), task


def test_bear_preset_paper_is_the_documented_table():
    """Pins --preset paper's kernel, sigma and lambda_GP to docs/bear.md's table and its sources."""
    tasks, rows = preset_table(DOCS[B])
    assert set(tasks) == set(B.PAPER_PRESETS)
    for i, task in enumerate(tasks):
        assert B.PAPER_PRESETS[task] == (rows["kernel"][i], float(rows["σ"][i]), float(rows["λ_GP"][i])), task
