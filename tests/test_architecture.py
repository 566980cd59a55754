"""The shape of the code: no import cycles, nothing imported upward, one method table.

Imports are read from the source (every ``import``, also those inside functions), so a cycle or
an upward import fails here even when it would only bite at run time.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

from d2t2.methods import METHODS, STAGE_NAMES, TOKEN_KINDS, Method

SRC = Path(__file__).resolve().parents[1] / "src"

#: Lower layers never import higher ones (same layer is fine). Follow one dataset upwards.
LAYERS = [
    ("d2t2.errors", "d2t2.home", "d2t2.methods", "d2t2.hardware", "d2t2.memory"),
    ("d2t2.nn", "d2t2.envs", "d2t2.data"),
    ("d2t2.collect", "d2t2.conditioning"),
    ("d2t2.stages",),
    ("d2t2.config",),
    ("d2t2.bundle", "d2t2.actors"),
    # serving and evaluation run the same actors and never import each other
    ("d2t2.serving",),
    ("d2t2.evaluation",),
    ("d2t2.tracking",),
    ("d2t2.pipeline", "d2t2.worker"),
    ("d2t2.sweep", "d2t2.fit"),
    ("d2t2.cli", "d2t2"),
]


def module_graph(root: Path = SRC) -> dict[str, set[str]]:
    """module -> the d2t2 modules it imports (resolved to modules that exist)."""
    mods = {
        ".".join(p.with_suffix("").relative_to(root).parts).removesuffix(".__init__"): p
        for p in root.rglob("*.py")
    }

    def target(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        deps = set()
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Import):
                names = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:
                    parts = pkg.split(".")[: len(pkg.split(".")) - n.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in n.names] + [base]
            else:
                continue
            deps |= {
                t
                for t in map(target, names)
                if t and t != m and not m.startswith(t + ".") and not t.startswith(m + ".")
            }
        graph[m] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[str]:
    seen: dict[str, int] = {}
    stack: list[str] = []
    out: set[str] = set()

    def dfs(u: str) -> None:
        seen[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if seen.get(v) == 1:
                out.add(" -> ".join([*stack[stack.index(v) :], v]))
            elif v not in seen:
                dfs(v)
        stack.pop()
        seen[u] = 2

    sys.setrecursionlimit(10_000)
    for m in sorted(graph):
        if m not in seen:
            dfs(m)
    return sorted(out)


def layer_of(module: str) -> int:
    best = None
    for rank, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and (
                best is None or len(name) > len(best[1])
            ):
                best = (rank, name)
    assert best is not None, f"{module} belongs to no layer: add it to LAYERS"
    return best[0]


def test_there_are_no_import_cycles():
    assert cycles(module_graph()) == []


def test_the_cycle_check_finds_a_cycle(tmp_path):
    pkg = tmp_path / "d2t2"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from d2t2.b import g\n")
    (pkg / "b.py").write_text("from d2t2 import a\n")
    assert cycles(module_graph(tmp_path)) == ["d2t2.a -> d2t2.b -> d2t2.a"]


def test_nothing_is_imported_upward():
    upward = [
        f"{m} (layer {layer_of(m)}) imports {d} (layer {layer_of(d)})"
        for m, deps in module_graph().items()
        for d in sorted(deps)
        if layer_of(d) > layer_of(m)
    ]
    assert upward == []


def test_only_tracking_talks_to_mlflow():
    talkers = []
    for path in (SRC / "d2t2").rglob("*.py"):
        tree = ast.parse(path.read_text())
        for n in ast.walk(tree):
            names = (
                [a.name for a in n.names]
                if isinstance(n, ast.Import)
                else [n.module or ""]
                if isinstance(n, ast.ImportFrom)
                else []
            )
            if any(x == "mlflow" or x.startswith("mlflow.") for x in names):
                talkers.append(str(path.relative_to(SRC)))
    allowed = {"d2t2/serving/pyfunc_model.py"}  # MLflow's own entry point for a version
    assert {t for t in talkers if t not in allowed} <= {
        t for t in talkers if t.startswith("d2t2/tracking")
    }


# --- the method table ------------------------------------------------------------------------


def produced_by(method: Method) -> set[str]:
    """The columns a method's policy can read: the data's own and those its stages produce."""
    from d2t2.stages import STAGES

    columns = {"returns_to_go", "rewards"}
    for stage in method.stages:
        columns |= set(STAGES[stage].produces)
    return columns


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_record_is_consistent(name):
    from d2t2.conditioning import Token
    from d2t2.stages import CONDITIONINGS, STAGES

    method = METHODS[name]
    assert method.name == name
    assert set(method.stages) <= set(STAGE_NAMES) <= set(STAGES)
    assert set(method.bundle_modules) <= set(method.stages)
    if method.actor == "iql":
        assert method.token is None and method.bundle_modules == ("value",)
        return
    assert method.token in TOKEN_KINDS and "policy" in method.bundle_modules
    if method.token == "none":
        assert method.training_column is None and method.evaluation_column is None
        return
    # the policy trains on a column its stages make, and is evaluated on one they make too
    assert method.training_column in produced_by(method)
    if method.actor == "steering":
        # its token is the critic's choice among g_zeta's codes, which needs the critic
        assert method.evaluation_column is None and "value" in method.bundle_modules
    else:
        assert method.evaluation_column in produced_by(method)
    # the evaluation token can be computed from the bundle's modules alone
    Token(method.token, {m: object() for m in method.bundle_modules})
    # the policy stage knows how to embed the token
    assert method.token in CONDITIONINGS


def test_a_broken_record_is_refused():
    with pytest.raises(ValueError, match="order"):
        Method("x", "", ("policy", "value"), "ours", token="value")
    with pytest.raises(ValueError, match="token"):
        Method("x", "", ("policy",), "ours", token="q")
    with pytest.raises(ValueError, match="policy"):
        Method("x", "", ("value",), "ours", token="value")


def test_serving_and_evaluation_never_import_each_other():
    crossing = [
        f"{m} imports {d}"
        for m, deps in module_graph().items()
        for d in sorted(deps)
        if {m.split(".")[:2][-1], d.split(".")[:2][-1]} == {"serving", "evaluation"}
    ]
    assert crossing == []


@pytest.mark.parametrize("kind", TOKEN_KINDS)
def test_the_policy_embeds_every_token_kind_as_its_record_says(kind):
    from d2t2.methods import TOKENS
    from d2t2.stages import PolicyStage

    latent_dim = 3 if TOKENS[kind].width == "latent" else None
    policy = PolicyStage(
        5, 2, True, conditioning=kind, cond_dim=latent_dim, n_embd=8, n_layer=1, n_head=1
    )
    assert policy.column == TOKENS[kind].column
    assert policy.hparams.cond_dim == TOKENS[kind].size(5, latent_dim)


def test_the_command_line_builds_without_torch():
    import subprocess

    code = "import sys, d2t2.cli; d2t2.cli.build_parser(); assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_no_module_over_600_lines_and_no_function_over_80():
    long_modules, long_functions = [], []
    for path in sorted((SRC / "d2t2").rglob("*.py")):
        text = path.read_text()
        if text.count("\n") > 600:
            long_modules.append(str(path.relative_to(SRC)))
        for node in ast.walk(ast.parse(text)):
            is_function = isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)
            if is_function and node.end_lineno - node.lineno + 1 > 80:
                long_functions.append(f"{path.relative_to(SRC)}:{node.name}")
    assert long_modules == [] and long_functions == []
