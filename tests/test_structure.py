"""The import graph of the project's packages (every import, module-level and inside functions):
no circle between modules, and `input_pipeline` reaches the simulator through one module only
(`input_pipeline/truth.py`: the evaluation columns computed with the simulator's own slip function).
"""

import ast
import collections

from conftest import ROOT


def _graph():
    mods = {}
    for pkg in ("jtrav", "input_pipeline"):
        for p in (ROOT / pkg).rglob("*.py"):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    edges = collections.defaultdict(set)
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods else node.module
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            edges[name].update(t for t in targets if t in mods and t != name)
    return mods, edges


def _cycles(nodes, edges):
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(root):
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(edges[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_planted_circle():
    edges = collections.defaultdict(set, {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}})
    assert _cycles(["a", "b", "c", "d"], edges) == [["a", "b", "c"]]


def test_no_module_imports_in_a_circle():
    mods, edges = _graph()
    assert len(mods) > 50 and edges["jtrav.sweep"]  # the walk found the tree and its imports
    assert _cycles(mods, edges) == []


def test_input_pipeline_reaches_the_simulator_through_truth_only():
    mods, edges = _graph()
    users = sorted(m for m in mods if m.startswith("input_pipeline") and any(t.startswith("jtrav.sim") for t in edges[m]))
    assert users == ["input_pipeline.truth"]


def test_one_commit_reader_for_runs_exports_and_tables(tmp_path):
    import subprocess

    from jtrav.files import git_commit

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    if head:  # a clone (CI): the full and the short form of HEAD
        assert git_commit(ROOT).removesuffix("+dirty") == head
        assert head.startswith(git_commit(ROOT, short=True).removesuffix("+dirty"))
    (tmp_path / "COMMIT").write_text("abc1234\n")  # a `git archive` snapshot carries its commit
    assert git_commit(tmp_path) == "abc1234"
    assert git_commit(tmp_path / "nowhere") == "unknown"


def test_real_data_readers_take_the_predictor_from_their_job():
    """jtrav/realdata reads real products; the job builds the Predictor (jtrav/inference.py, which
    itself reads the training camera through realdata) and passes it in: no package circle."""
    mods, edges = _graph()
    assert not [m for m in mods if m.startswith("jtrav.realdata") and "jtrav.inference" in edges[m]]
    assert any(t.startswith("jtrav.realdata") for t in edges["jtrav.inference"])
