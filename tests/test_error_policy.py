"""Every error that prob3d raises for bad input is a ``Prob3dError`` (one line inside ``ns-train``, exit status 2 in
our CLIs); plain built-in exceptions are left only where no input can reach them, and each of those is listed here.

The check reads the package's source with :mod:`ast`: every ``raise <BuiltinError>(...)`` in ``prob3d_plugins/`` and
``method_configs/`` must match an :data:`ALLOWED` entry (file, enclosing function and the start of the message, so
the list survives line shifts). A new ``raise ValueError("...")`` in a library module fails this test: raise one of
:mod:`prob3d_plugins.common.errors`' classes (``ConfigError``, ``DataError``, ``MissingFileError``,
``OutputExistsError``, or the package's own subclass) instead, or, if it really is an internal invariant, add it to
:data:`ALLOWED` with the reason.
"""

from __future__ import annotations

import ast
import builtins
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence

import pytest

from prob3d_plugins.common import errors

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("prob3d_plugins", "method_configs")

BUILTIN_ERRORS = frozenset(
    name
    for name, obj in vars(builtins).items()
    if isinstance(obj, type) and issubclass(obj, BaseException) and name != "SystemExit"  # an exit status, no error
)


@dataclass(frozen=True)
class Allowed:
    """A plain built-in raise that no user input can reach."""

    file: str
    """Path relative to the repository root."""
    function: str
    """Enclosing function as a dotted path of its classes and functions (``Class.method``; ``<module>`` at module
    level)."""
    message: str
    """Start of the message (an f-string's fields read ``{}``)."""
    reason: str
    """Why no input reaches it."""


ALLOWED: Sequence[Allowed] = (
    Allowed(
        "prob3d_plugins/common/compat.py",
        "lpips_weights_url",
        "net_type must be one of",
        "torchmetrics' own LPIPS argument check, mirrored; nerfstudio and prob3d pass a fixed net_type",
    ),
    Allowed(
        "prob3d_plugins/common/compat.py",
        "offline_lpips_class.OfflineLPIPS.__init__",
        "net_type must be one of",
        "the same torchmetrics argument check in the offline LPIPS class",
    ),
    Allowed(
        "prob3d_plugins/common/compat.py",
        "_real_lpips_class",
        "the real torchmetrics LPIPS class",
        "invariant of the compat patch (the class it replaced must stay reachable)",
    ),
    Allowed(
        "prob3d_plugins/disentangle/bounds.py",
        "mask_hull_bounds",
        "mask hull: {} masks for {} cameras",
        "callers read one mask per camera; a count mismatch is a programming error",
    ),
    Allowed(
        "prob3d_plugins/kplanes/losses.py",
        "plane_tv",
        "{} scales of space planes but {} of space-time planes",
        "the field builds both plane lists with the same scales",
    ),
    Allowed(
        "prob3d_plugins/kplanes/losses.py",
        "weight_from_original",
        "no original normalisation known for loss term",
        "called by method_configs with the fixed loss-term names",
    ),
    Allowed(
        "prob3d_plugins/laplace/jacobians.py",
        "ray_jacobians",
        "expected one call of the model's field per render",
        "an internal invariant: every model laplace.methods accepts calls its perturbed field at least once per "
        "render (the others are refused with UnsupportedRunError before the Jacobians are taken)",
    ),
    Allowed(
        "prob3d_plugins/nerfbusters/terms.py",
        "NerfbustersTerms.visibility_term",
        "the visibility loss needs the training cameras",
        "NerfbustersPipeline, which every nerfbusters method uses, sets them",
    ),
    Allowed(
        "prob3d_plugins/nerfbusters/unet3d.py",
        "UNet3D.embed",
        "this prior is conditioned on the cube scale",
        "the model and the prior trainer always pass the cube scales",
    ),
    Allowed(
        "prob3d_plugins/protocol/visibility.py",
        "FrustumCameras.from_c2w",
        "got {} depth maps for {} cameras",
        "the evaluation reads one depth map per camera",
    ),
    Allowed(
        "prob3d_plugins/protocol/visibility.py",
        "frustum_visibility_counts",
        "points must have shape (..., 3)",
        "tensor-shape check of a library function; callers pass positions",
    ),
    Allowed(
        "prob3d_plugins/protocol/visibility.py",
        "frustum_visibility_counts",
        "the occlusion-aware visibility test needs the cameras' depth maps",
        "the nerfbusters-data parser refuses occlusion-aware visibility without depths (TwoVideoDataError)",
    ),
    Allowed(
        "prob3d_plugins/triplane/model.py",
        "LatentTable.__init__",
        "rank {} outside world size {}",
        "rank and world size come from torch.distributed",
    ),
    Allowed(
        "prob3d_plugins/triplane/model.py",
        "LatentTable.rows",
        "rank {} does not hold scenes",
        "the collection datamanager gives each rank only its own scenes",
    ),
)


@dataclass(frozen=True)
class PlainRaise:
    """A ``raise`` of a built-in exception class found in the source."""

    file: str
    function: str
    exception: str
    message: str
    line: int

    def __str__(self) -> str:
        return f"{self.file}:{self.line} ({self.function}): raise {self.exception}({self.message!r})"


def _message(call: ast.expr) -> str:
    """The literal start of a raise's first argument; f-string fields read ``{}``; '' when it is not a literal."""
    if not isinstance(call, ast.Call) or not call.args:
        return ""
    arg = call.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    if isinstance(arg, ast.JoinedStr):
        return "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in arg.values)
    return ""


def plain_raises(source: str, file: str) -> List[PlainRaise]:
    """Every ``raise X(...)`` / ``raise X`` of ``source`` whose ``X`` is a built-in exception class."""
    tree = ast.parse(source, filename=file)
    found: List[PlainRaise] = []

    def visit(node: ast.AST, function: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                visit(child, child.name if function == "<module>" else f"{function}.{child.name}")
                continue
            if isinstance(child, ast.Raise) and child.exc is not None:
                target = child.exc.func if isinstance(child.exc, ast.Call) else child.exc
                if isinstance(target, ast.Name) and target.id in BUILTIN_ERRORS:
                    found.append(PlainRaise(file, function, target.id, _message(child.exc), child.lineno))
            visit(child, function)

    visit(tree, "<module>")
    return found


def is_allowed(raised: PlainRaise, allowed: Sequence[Allowed] = ALLOWED) -> Optional[Allowed]:
    """The allow-list entry that covers ``raised``, or None."""
    for entry in allowed:
        if (entry.file, entry.function) == (raised.file, raised.function) and raised.message.startswith(entry.message):
            return entry
    return None


def violations(source: str, file: str, allowed: Sequence[Allowed] = ALLOWED) -> List[PlainRaise]:
    """The plain built-in raises of ``source`` that the allow-list does not cover."""
    return [r for r in plain_raises(source, file) if is_allowed(r, allowed) is None]


def _package_sources() -> List[tuple[str, str]]:
    files = sorted(p for top in SCANNED for p in (ROOT / top).rglob("*.py"))
    assert len(files) > 40, "the package's sources were not found"
    return [(p.relative_to(ROOT).as_posix(), p.read_text(encoding="utf-8")) for p in files]


def test_every_plain_builtin_raise_in_the_package_is_an_allowed_internal_one() -> None:
    bad = [str(r) for file, source in _package_sources() for r in violations(source, file)]
    assert not bad, (
        "plain built-in exceptions for what may be bad input (raise a prob3d_plugins.common.errors class, or "
        "allow-list an internal invariant in tests/test_error_policy.py):\n" + "\n".join(bad)
    )


def test_every_allow_list_entry_still_matches_a_raise() -> None:
    raised = [r for file, source in _package_sources() for r in plain_raises(source, file)]
    stale = [e for e in ALLOWED if not any(is_allowed(r, [e]) for r in raised)]
    assert not stale, f"allow-list entries that match no raise any more (remove them): {stale}"
    assert all(e.reason.strip() for e in ALLOWED)


def test_the_checker_fails_on_a_new_user_facing_value_error() -> None:
    source = """
from prob3d_plugins.common.errors import ConfigError

def resolution_of(value):
    if value <= 0:
        raise ValueError(f"resolution must be positive, got {value}")
    if value > 4096:
        raise ConfigError(f"resolution {value} is too large")
    return value

class Grid:
    def rows(self, scenes):
        raise RuntimeError

def main():
    raise SystemExit(2)
"""
    found = violations(source, "prob3d_plugins/kplanes/new_module.py")
    assert [(r.function, r.exception, r.message, r.line) for r in found] == [
        ("resolution_of", "ValueError", "resolution must be positive, got {}", 6),
        ("Grid.rows", "RuntimeError", "", 13),
    ]
    # an allow-list entry covers only its own file, function and message
    entry = Allowed("prob3d_plugins/kplanes/new_module.py", "resolution_of", "resolution must be", "test")
    assert [r.function for r in violations(source, "prob3d_plugins/kplanes/new_module.py", [entry])] == ["Grid.rows"]
    assert len(violations(source, "prob3d_plugins/kplanes/other.py", [entry])) == 2
    moved = Allowed("prob3d_plugins/kplanes/new_module.py", "main", "resolution must be", "test")
    assert len(violations(source, "prob3d_plugins/kplanes/new_module.py", [moved])) == 2


def test_no_raise_message_literal_spans_lines() -> None:
    """Our errors print as one line: no message literal of a raise holds a newline."""
    multi = []
    for file, source in _package_sources():
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and "\n" in _message(node.exc):
                multi.append(f"{file}:{node.lineno}")
    assert not multi, multi


@pytest.mark.parametrize(
    ("cls", "builtin"),
    [
        (errors.ConfigError, ValueError),
        (errors.DataError, ValueError),
        (errors.TwoVideoDataError, ValueError),
        (errors.MissingFileError, FileNotFoundError),
        (errors.OutputExistsError, FileExistsError),
    ],
)
def test_shared_error_classes_keep_their_builtin_base(cls: type, builtin: type) -> None:
    assert issubclass(cls, errors.Prob3dError) and issubclass(cls, builtin)
