"""Every public name has a docstring, and numpydoc parameter lists match signatures.

Like python-control's docstring test: a ``Parameters`` section, where there is
one, must name every argument of the signature and nothing that is not one.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re

import pytest

PACKAGES = ("ipmc_opt", "identification", "design", "tuning")


def public_modules():
    for name in PACKAGES:
        pkg = importlib.import_module(name)
        yield pkg
        for info in pkgutil.walk_packages(pkg.__path__, prefix=name + "."):
            if not info.name.rsplit(".", 1)[-1].startswith("_"):
                yield importlib.import_module(info.name)


def public_objects():
    seen = set()
    for module in public_modules():
        for attr, obj in vars(module).items():
            if attr.startswith("_") or not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue
            if getattr(obj, "__module__", None) != module.__name__ or id(obj) in seen:
                continue
            seen.add(id(obj))
            yield f"{module.__name__}.{attr}", obj
            if inspect.isclass(obj):
                for m_name, member in vars(obj).items():
                    if m_name.startswith("_") or not inspect.isfunction(member):
                        continue
                    yield f"{module.__name__}.{attr}.{m_name}", member


OBJECTS = list(public_objects())


def test_there_is_something_to_check():
    assert len(OBJECTS) > 100


@pytest.mark.parametrize("name, obj", OBJECTS, ids=[n for n, _ in OBJECTS])
def test_public_name_has_docstring(name, obj):
    assert inspect.getdoc(obj), f"{name} has no docstring"


def documented_parameters(doc: str) -> list[str] | None:
    m = re.search(r"^Parameters\n-{3,}\n(.*?)(?:^\S[^\n]*\n-{3,}\n|\Z)", doc, flags=re.S | re.M)
    if not m:
        return None
    names = []
    for line in m.group(1).splitlines():
        if line and not line[0].isspace():
            head = line.split(":")[0]
            names += [n.strip().lstrip("*") for n in head.split(",")]
    return names


@pytest.mark.parametrize("name, obj", OBJECTS, ids=[n for n, _ in OBJECTS])
def test_documented_parameters_match_signature(name, obj):
    doc = inspect.getdoc(obj) or ""
    documented = documented_parameters(doc)
    if documented is None:
        return
    target = obj.__init__ if inspect.isclass(obj) and "__init__" in vars(obj) else obj
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return
    actual = [p for p in sig.parameters if p not in ("self", "cls")]
    if inspect.isclass(obj) and "__init__" not in vars(obj):
        # dataclass: the documented fields are the constructor arguments
        actual = [p for p in inspect.signature(obj).parameters]
    unknown = [d for d in documented if d not in actual]
    missing = [a for a in actual if a not in documented and not a.startswith("_")
               and sig.parameters.get(a, None) is not None
               and sig.parameters[a].kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)]
    assert not unknown, f"{name}: documents {unknown}, which the signature does not have"
    assert not missing, f"{name}: Parameters section does not document {missing}"
