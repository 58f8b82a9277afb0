"""The fit benchmark's table: what the README shows is what its results files hold."""

import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_fit", ROOT / "benchmarks" / "bench_fit.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_fit"] = module            # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_readme_fit_table_is_the_results_files():
    bench = _bench()
    readme = (ROOT / "README.md").read_text()
    begin, end = "<!-- fit: python benchmarks/bench_fit.py --table -->\n", "<!-- end fit -->"
    assert begin in readme and end in readme, "README.md lacks the fit table's markers"
    assert readme.split(begin, 1)[1].split(end, 1)[0] == bench.table() + "\n"


def test_every_finished_row_is_a_row_of_the_benchmark_and_ran_its_steps():
    bench = _bench()
    for path in sorted((ROOT / "results" / "fit").glob("*.json")):
        row = json.loads(path.read_text())
        assert row["name"] == path.stem and row["name"] in bench.ROWS
        steps = [point[0] for point in row["curve"]]
        assert steps[0] == 0 and steps == sorted(steps)
        if row["diverged"]:                       # the curve ends at the last evaluation before it
            assert steps[-1] < row["diverged"] == row["steps"] <= 2000
        else:
            assert steps[-1] == row["steps"] == 2000
        against = bench.ROWS[row["name"]].against
        assert not against or against in bench.ROWS
