"""The package's layout: a public face over private modules, imports that run one way.

Every import of every module of ``anticipax._src`` is read from its source (imports inside
functions included). The graph of modules importing modules has no cycle; no implementation
module imports the package's ``__init__`` (the public face) or another module's private
(underscored) name; imports of the package's own modules sit at the top of the file, where a
reader sees them.
"""

import ast
import pathlib

import anticipax

ROOT = pathlib.Path(anticipax.__file__).parent
SRC = ROOT / "_src"


def _modules():
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        name = ".".join(rel.parts)
        if name.endswith(".__init__"):
            name = name[: -len(".__init__")]
        out[name] = path
    return out


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(modules):
    """``(module, imported module, names, inside a function)`` for every import of the package."""
    out = []
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        is_package = path.name == "__init__.py"
        parents = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                parents[child] = node

        def in_function(node):
            while node in parents:
                node = parents[node]
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    return True
            return False

        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                target = _resolve(name, node, is_package)
                if not target.startswith("anticipax"):
                    continue
                names = [a.name for a in node.names]
                # "from . import quaternion" imports a module: count it as that module
                for a in names:
                    if f"{target}.{a}" in modules:
                        out.append((name, f"{target}.{a}", [], in_function(node)))
                        names = [n for n in names if n != a]
                if names or target in modules or target == "anticipax":
                    out.append((name, target, names, in_function(node)))
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("anticipax"):
                        out.append((name, a.name, [], in_function(node)))
    return out


def test_no_cycle_no_reach_in_and_imports_at_the_top():
    modules = _modules()
    edges = _imports(modules)
    assert len(modules) > 30
    upward = [(a, b) for a, b, _, _ in edges if b == "anticipax" or (b.startswith("anticipax.") and "_src" not in b)]
    assert not upward, f"implementation modules importing the public face: {upward}"
    private = [(a, b, n) for a, b, names, _ in edges for n in names if n.startswith("_") and n != "__version__"]
    assert not private, f"private names imported across modules: {private}"
    inside = sorted({(a, b) for a, b, _, f in edges if f})
    assert not inside, f"imports of the package inside functions (move them to the top): {inside}"
    graph = {m: set() for m in modules}
    for a, b, _, _ in edges:
        if b in graph and b != a:
            graph[a].add(b)
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n, stack + [n])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_public_functions_do_not_shadow_modules():
    for name in anticipax.__all__:
        obj = getattr(anticipax, name)
        if callable(obj) and not isinstance(obj, type):
            assert not (ROOT / f"{name}.py").exists() and not (ROOT / name).is_dir(), name
