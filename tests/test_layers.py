"""The package's layers point one way: the math imports no task and no simulator, the Lift
task no simulator, and nothing imports a layer above its own (read from the sources' imports,
relative ones resolved)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Layer of each subpackage, lowest first; a module may import its own layer and those below.
LAYERS = ("math", "lift", "envs", "datasets", "eval")
SIMULATORS = ("robosuite", "mujoco")


def _layer_of(module: str) -> str | None:
    """The layer of a module ``stablenode_policy.X...``; ``None`` for the top (cli, package)."""
    parts = module.split(".")
    if parts[0] != "stablenode_policy":
        return None
    if len(parts) == 1 or parts[1] in ("cli", "__init__"):
        return None
    return parts[1] if parts[1] in LAYERS else "math"


def _modules():
    folders = {"stablenode_policy": "stablenode_policy", "envs": "stablenode_policy.envs"}
    folders |= {"datasets": "stablenode_policy.datasets", "eval": "stablenode_policy.eval"}
    for folder, package in folders.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((package, *rel)).removesuffix(".__init__")
            yield name, path


def _imports(name: str, path: Path):
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target
            yield from (f"{target}.{alias.name}" for alias in node.names)


MODULES = list(_modules())


def test_every_module_of_the_package_is_read():
    names = {name for name, _ in MODULES}
    assert {"stablenode_policy.dynamics", "stablenode_policy.lift.policy"} <= names
    assert {"stablenode_policy.envs.lift", "stablenode_policy.eval.certificate.verify"} <= names
    assert len(names) > 50


@pytest.mark.parametrize("name,path", MODULES, ids=[name for name, _ in MODULES])
def test_no_module_imports_a_layer_above_its_own(name, path):
    own = _layer_of(name)
    if own is None:  # the command line and the package's front door sit on top
        return
    rank = LAYERS.index(own)
    for target in _imports(name, path):
        layer = _layer_of(target)
        if layer is not None and target.split(".")[:2] != name.split(".")[:2]:
            assert LAYERS.index(layer) <= rank, f"{name} ({own}) imports {target} ({layer})"
        if rank < LAYERS.index("envs"):
            assert target.split(".")[0] not in SIMULATORS, f"{name} ({own}) imports {target}"


#: Lines past which a module must say in its docstring why it is one module ("Why one module:").
LONG_MODULE = 420


def test_a_long_module_says_why_it_is_one():
    """No module of the package (nor a benchmark) runs past ~400 lines without its reason."""
    paths = [path for _, path in MODULES] + sorted((ROOT / "benchmarks").glob("*.py"))
    long = [p for p in paths if len(p.read_text().splitlines()) > LONG_MODULE]
    assert long, "no long module found: the scan is broken (envs/lift.py is over the mark)"
    unexplained = [
        str(p.relative_to(ROOT))
        for p in long
        if "Why one module:" not in (ast.get_docstring(ast.parse(p.read_text())) or "")
    ]
    assert not unexplained, f"modules over {LONG_MODULE} lines without their reason: {unexplained}"
