"""The house rules of the package layout, checked on the source: one owner of the scene geometry, no import cycle and
no import upward, folders of a size, files and functions that read in one sitting, and nothing that points outside the
repository."""

import ast
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "topogpt"
SOURCES = sorted(PACKAGE.rglob("*.py"))


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in SOURCES}


def imports_of(path: Path) -> set[str]:
    """Every topogpt module a file imports, at module level or inside a function (`from a import b` counts b when b
    is a module); imports for type checkers only (`if TYPE_CHECKING:`) run never and are left out."""
    out = set()
    tree = ast.parse(path.read_text())
    typing_only = {
        id(n)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and ast.unparse(block.test).endswith("TYPE_CHECKING")
        for stmt in block.body
        for n in ast.walk(stmt)
    }
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("topogpt")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("topogpt"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES}
    return {m for m in out if m in MODULES}


def test_the_import_graph_has_no_cycle():
    graph = {m: imports_of(p) - {m} for m, p in MODULES.items()}
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n) :] + [n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                visit(n, [*stack, n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_bev_default_literal_lives_in_one_module():
    literal = re.compile(r"\(\s*-\s*52(\.0*)?\s*,\s*52(\.0*)?\s*\)|\(\s*-\s*32(\.0*)?\s*,\s*32(\.0*)?\s*\)")
    holders = sorted(str(p.relative_to(ROOT)) for p in SOURCES if literal.search(p.read_text()))
    assert holders == ["topogpt/data/scene/bev.py"]


def test_only_the_geometry_owner_and_the_tokenizer_define_special_ids_and_tokens_per_lane():
    owners = {"topogpt/data/scene/bev.py", "topogpt/data/scene/tokenizer.py"}
    definition = re.compile(
        r"^\s*(class\s+SpecialToken\b|(PAD|SOS|SEP|EOS|NUM_SPECIAL|GROUP|LANE_TOKENS|TOKENS_PER_LANE)\s*=\s*\d)", re.M
    )
    found = sorted(str(p.relative_to(ROOT)) for p in SOURCES if definition.search(p.read_text()))
    assert set(found) <= owners, found
    assert "topogpt/data/scene/bev.py" in found


LAYERS = (
    ("topogpt", "topogpt.types"),
    ("topogpt.data", "topogpt.data.scene"),
    ("topogpt.data.maps",),
    ("topogpt.data.cameras",),
    ("topogpt.data.batches",),
    ("topogpt.data.openlanev2",),
    ("topogpt.config", "topogpt.metrics", "topogpt.losses", "topogpt.generate", "topogpt.viz"),
    ("topogpt.checkpoints", "topogpt.models"),
    ("topogpt.lightning",),
    ("topogpt.evaluate", "topogpt.cli"),
    ("topogpt.tools",),
)
"""The package from the ground up: the pipeline's data stages, then what reads scenes (configs, metrics, losses,
decoding, pictures), the models and checkpoints, the Lightning modules, the command lines and the tools. A module
imports its own layer and those below it, never one above."""


def layer_of(module: str) -> int:
    best = max((p for layer in LAYERS for p in layer if module == p or module.startswith(p + ".")), key=len)
    return next(i for i, layer in enumerate(LAYERS) if best in layer)


def test_every_module_has_a_layer():
    for m in MODULES:
        layer_of(m)  # raises where none matches


def test_no_module_imports_one_above_it():
    up = sorted(
        f"{m} (layer {layer_of(m)}) imports {n} (layer {layer_of(n)})"
        for m, p in MODULES.items()
        for n in imports_of(p)
        if layer_of(n) > layer_of(m)
    )
    assert not up, "\n".join(up)


def package_lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def test_no_folder_holds_over_a_quarter_of_the_package():
    total = sum(package_lines(p) for p in SOURCES)
    own: dict[Path, int] = {}
    for p in SOURCES:
        own[p.parent] = own.get(p.parent, 0) + package_lines(p)
    big = {str(d.relative_to(ROOT)): f"{n / total:.0%}" for d, n in own.items() if n > 0.25 * total}
    assert not big, big


def test_no_package_file_is_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in SOURCES if (n := package_lines(p)) > 500}
    assert not long, long


def test_no_function_is_over_80_lines():
    long = sorted(
        f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for p in SOURCES
        for node in ast.walk(ast.parse(p.read_text()))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80
    )
    assert not long, "\n".join(long)


def test_the_paper_model_has_no_branches_for_its_variants():
    text = (PACKAGE / "models" / "alst.py").read_text()
    for word in ("point_axis", "point_scene", "pointer", "_cells", "encoder_coords"):
        assert word not in text, word


def test_lightning_modules_define_no_layers():
    for path in (PACKAGE / "lightning").glob("*.py"):
        tree = ast.parse(path.read_text())
        calls = {ast.unparse(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
        assert not {c for c in calls if c.startswith(("nn.", "torch.nn."))}, path


def test_nothing_in_the_repository_points_outside_it():
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    text = {".py", ".md", ".yaml", ".ipynb", ".toml", ".txt", ".sh"}
    files = [ROOT / f for f in tracked if (ROOT / f).suffix in text or f.startswith(".ci/")]
    files += [p for p in (ROOT / "docs").rglob("*.md")]
    outside = ".." + "/shared"  # the notes beside the repository, which users who clone it do not have
    hits = sorted({str(f.relative_to(ROOT)) for f in files if f.is_file() and outside in f.read_text()})
    assert hits == [], hits
