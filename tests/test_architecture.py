"""The layering of docs/architecture.md, checked on the source: no import cycles between vitrina's
subpackages (imports inside functions count too), no file of vitrina/train over 400 lines, and no
reference to files a clone of the repository does not have."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "vitrina"


def unit_of(module: str) -> str | None:
    """``vitrina.train.run`` -> ``train``; ``vitrina.cli`` -> ``cli``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "vitrina" else None


def import_graph() -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for path in ROOT.rglob("*.py"):
        unit = path.relative_to(ROOT).parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module] + ([f"vitrina.{a.name}" for a in node.names] if node.module == "vitrina" else [])
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                target = unit_of(name)
                if target and target != unit:
                    edges.setdefault(unit, set()).add(target)
    return edges


def cycles(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    def reach(start):
        seen, stack = set(), [start]
        while stack:
            for nxt in edges.get(stack.pop(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    stack.append(nxt)
        return seen

    return sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in reach(b)})


def test_no_cycles_between_subpackages():
    assert cycles(import_graph()) == []


def test_the_graph_checker_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [("a", "b"), ("a", "c"), ("b", "c")]


def test_train_files_stay_small():
    sizes = {p.name: len(p.read_text().splitlines()) for p in (ROOT / "train").glob("*.py")}
    assert max(sizes.values()) <= 400, sizes


def test_no_references_outside_the_repository():
    for path in ROOT.rglob("*.py"):
        text = path.read_text()
        assert "DESIGN.md" not in text and "shared/notes" not in text, path
