"""bench/results.py: the bench tables become docs/results.md and the README's summary block."""
import importlib.util
import json
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
spec = importlib.util.spec_from_file_location("bench_results", os.path.join(ROOT, "bench", "results.py"))
results = importlib.util.module_from_spec(spec)
spec.loader.exec_module(results)


def _summary(i):
    return {"map": "sphere", "input": f"mesh{i}", "size": f"{i} triangles", "seconds": 0.5,
            "folds": 0, "coverage": "1.000", "distortion": "area p95 0.1", "targets": "PASS"}


def test_collect_rewrites_results_and_only_the_readme_block(tmp_path):
    out = tmp_path / "out"
    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\nbefore\n\n{results.BEGIN}\nold figures\n{results.END}\n\nafter\n")
    results.write("overlay", [{"pair": "a x b", "overlay s": 1.23456}], ["pair", "overlay s"],
                  title="Overlay", summary=[_summary(99)], commit="abc1234", out_dir=str(out))
    results.write("surface", [["m", 1], ["n", 2]], ["mesh", "tris"], title="Surface",
                  text=["a note"], summary=[_summary(i) for i in range(12)], commit="abc1234",
                  out_dir=str(out))
    assert json.loads((out / "surface.json").read_text())["rows"] == [["m", "1"], ["n", "2"]]
    n = results.collect(str(out), str(tmp_path / "results.md"), str(readme))
    assert n == 2
    md = (tmp_path / "results.md").read_text()
    assert md.index("## Surface") < md.index("## Overlay")      # ORDER, not file order
    assert "| a x b | 1.23 |" in md and "a note" in md and "Commit abc1234" in md
    text = readme.read_text()
    assert text.startswith("# Title\n\nbefore\n\n") and text.endswith("\n\nafter\n")
    assert "old figures" not in text and "commit abc1234" in text
    block = text[text.index(results.BEGIN):text.index(results.END)]
    rows = [ln for ln in block.splitlines() if ln.startswith("| sphere")]
    assert len(rows) == results.SUMMARY_ROWS          # 12 + 1 summary rows, cut to the first 10
    assert all(ln.count("|") == len(results.SUMMARY_COLUMNS) + 1 for ln in rows)


def test_a_readme_without_the_block_is_an_error(tmp_path):
    out = tmp_path / "out"
    results.write("surface", [["m"]], ["mesh"], out_dir=str(out))
    readme = tmp_path / "README.md"
    readme.write_text("# no block\n")
    try:
        results.collect(str(out), str(tmp_path / "results.md"), str(readme))
    except ValueError as e:
        assert "results block" in str(e)
    else:
        raise AssertionError("a README without the results block was accepted")
    assert readme.read_text() == "# no block\n"


def test_the_readme_has_its_block():
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    assert 0 <= text.index(results.BEGIN) < text.index(results.END)
