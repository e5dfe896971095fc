"""The layers of docs/architecture.md, checked from the source: no import circle, no import that runs back up, and no
module over the size bar."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINE_BAR = 400
# The pure maths and the foundations, which the modes build on and which import neither mode.
FOUNDATIONS = ("grpo_lm.advantages", "grpo_lm.losses", "grpo_lm.loss_variants", "grpo_lm.errors", "grpo_lm.outputs", "grpo_lm.trackers",
               "grpo_lm.checkpoints", "grpo_lm.manifests", "grpo_lm.launch", "grpo_lm.argparsing", "grpo_lm.trl_options", "grpo_lm.presets",
               "grpo_lm.config_checks", "grpo_lm.config", "grpo_lm.inference_config", "grpo_lm.objective_config", "grpo_lm.trainer_config",
               "grpo_lm.generation_kwargs")


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def runtime_imports(path: Path) -> set[str]:
    """The grpo_lm / reward_fns modules ``path`` imports when it runs (``if TYPE_CHECKING:`` blocks left out)."""
    tree = ast.parse(path.read_text())
    skipped = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING"
               for n in ast.walk(node)}
    found = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("grpo_lm", "reward_fns"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] in ("grpo_lm", "reward_fns"))
    return found


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for pkg in ("grpo_lm", "reward_fns") for p in (ROOT / pkg).rglob("*.py")}
    return {name: {d for d in runtime_imports(p) if d in files and d != name and not name.startswith(d + ".")}
            for name, p in files.items()}


def test_no_module_imports_itself_through_others():
    g = graph()
    visiting: list[str] = []
    done: set[str] = set()

    def visit(node: str) -> None:
        assert node not in visiting, "import circle: " + " -> ".join([*visiting[visiting.index(node):], node])
        if node in done:
            return
        visiting.append(node)
        for dep in sorted(g[node]):
            if dep != "grpo_lm" and dep in g:  # the package facade imports the trainer lazily; it is not a layer
                visit(dep)
        visiting.pop()
        done.add(node)

    for name in sorted(g):
        visit(name)


def test_imports_run_down_the_layers():
    g = graph()
    for name, deps in sorted(g.items()):
        for dep in sorted(deps):
            if name.startswith("reward_fns"):
                assert not dep.startswith("grpo_lm"), f"{name} imports {dep}: reward functions know nothing of the trainer"
            if name in ("grpo_lm.advantages", "grpo_lm.losses", "grpo_lm.loss_variants"):
                assert dep in ("grpo_lm.errors", "grpo_lm.loss_variants") or dep.startswith("grpo_lm.loss_variants."), \
                    f"{name} imports {dep}: the shared maths stays pure"
            if name in FOUNDATIONS:
                assert not dep.startswith(("grpo_lm.lm", "grpo_lm.classic", "grpo_lm.cli")), f"{name} imports {dep}, a layer above it"
            if name.startswith("grpo_lm.lm"):
                assert not dep.startswith(("grpo_lm.classic", "grpo_lm.cli")), f"{name} imports {dep}"
            if name.startswith("grpo_lm.classic"):
                assert not dep.startswith(("grpo_lm.lm", "grpo_lm.cli")), f"{name} imports {dep}"


def test_no_module_is_over_the_bar():
    for pkg in ("grpo_lm", "reward_fns"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            lines = len(path.read_text().splitlines())
            assert lines <= LINE_BAR, f"{path.relative_to(ROOT)} has {lines} lines, over {LINE_BAR}: split it by concern"
