"""Every code the server can send is in ``ErrorCode`` and in SPEC.md, section 6.

The set comes from two places: the enum, and a scan of the source (``ast``) of the service
and the protocol package for the codes handed to the error constructors and message
builders (``ApiError``, ``AuthError``, ``ProtocolError``, ``Refusal``, ``error``,
``warning``, ``bye``, ``error_body``, ..., and the subclasses of the error classes). A code
given there as a string literal instead of an ``ErrorCode`` member fails the test, so a new
free string cannot slip past SPEC.md (mypy, strict on the service, refuses it as well).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

from posecast_protocol.errors import ErrorCode

ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "protocol" / "SPEC.md"
SCANNED = [
    *sorted((ROOT / "server" / "posecast" / "service").rglob("*.py")),
    *sorted((ROOT / "protocol" / "posecast_protocol").rglob("*.py")),
]

#: Callables that take an error code, and the position of the code among their arguments.
CODE_ARGUMENTS = {
    "ApiError": (1,),
    "AuthError": (1,),
    "ProtocolError": (0,),
    "Refusal": (0, 2),
    "error": (0,),
    "error_message": (0,),
    "warning": (0,),
    "bye": (0,),
    "error_body": (0,),
    "answer": (1,),
}


def spec_codes() -> dict[str, tuple[str, str]]:
    """Section 6 of SPEC.md: code -> (where, meaning)."""
    text = SPEC.read_text()
    section = text[text.index("## 6. Error codes") : text.index("## 7. Limits")]
    rows = re.findall(r"^\| `([a-z_]+)` \| ([^|]+) \| ([^|]+) \|$", section, re.MULTILINE)
    out: dict[str, tuple[str, str]] = {}
    for code, where, meaning in rows:
        assert code not in out, f"{code} is listed twice"
        out[code] = (where.strip(), meaning.strip())
    return out


#: A string that looks like a code (``unknown_character``, ``forbidden``).
CODE_SHAPE = re.compile(r"[a-z]+(_[a-z]+)*")
#: The exceptions that carry a code; their subclasses (found in the source) do too.
ERROR_BASES = {"ApiError", "AuthError", "ProtocolError"}


def _callee(node: ast.Call) -> str | None:
    """The name a call is made by: ``f(...)`` or ``self.f(...)`` (not ``log.error``)."""
    if isinstance(node.func, ast.Name):
        return node.func.id
    if isinstance(node.func, ast.Attribute) and isinstance(node.func.value, ast.Name):
        if node.func.value.id == "self" and node.func.attr == "error":
            return "error"
    return None


def error_classes(trees: list[ast.Module]) -> set[str]:
    """``ERROR_BASES`` and every class of ``trees`` derived from them (by name)."""
    found = set(ERROR_BASES)
    grew = True
    while grew:
        grew = False
        for tree in trees:
            for node in ast.walk(tree):
                if isinstance(node, ast.ClassDef) and node.name not in found:
                    bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
                    if bases & found:
                        found.add(node.name)
                        grew = True
    return found


def scan(source: str, where: str, errors: set[str] = ERROR_BASES) -> tuple[set[str], list[str]]:
    """The ``ErrorCode`` members ``source`` names, and the string literals it passes where
    a code goes (``where:line: 'text'``): at the code's place in ``CODE_ARGUMENTS``, or
    anywhere among the arguments of a class in ``errors`` if it looks like a code."""
    tree = ast.parse(source)
    members: set[str] = set()
    free: list[str] = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id == "ErrorCode"
        ):
            members.add(node.attr)
        if not isinstance(node, ast.Call):
            continue
        name = _callee(node)
        if name in CODE_ARGUMENTS:
            args = [node.args[i] for i in CODE_ARGUMENTS[name] if i < len(node.args)]
            args += [k.value for k in node.keywords if k.arg in ("code", "bye_code")]
        elif name in errors:
            args = [
                a
                for a in [*node.args, *(k.value for k in node.keywords)]
                if isinstance(a, ast.Constant)
                and isinstance(a.value, str)
                and CODE_SHAPE.fullmatch(a.value)
            ]
        else:
            continue
        for a in args:
            if isinstance(a, ast.Constant) and isinstance(a.value, str):
                free.append(f"{where}:{a.lineno}: {a.value!r}")
    return members, free


def test_spec_lists_every_code_of_the_enum_and_no_other() -> None:
    spec = spec_codes()
    enum = {c.value for c in ErrorCode}
    assert sorted(enum - set(spec)) == [], "codes missing from SPEC.md, section 6"
    assert sorted(set(spec) - enum) == [], "codes in SPEC.md that ErrorCode lacks"
    for code, (where, meaning) in spec.items():
        assert where and meaning, code


def test_the_server_sends_only_enum_codes() -> None:
    members: set[str] = set()
    free: list[str] = []
    sources = {path: path.read_text() for path in SCANNED}
    errors = error_classes([ast.parse(src) for src in sources.values()])
    assert {"ApiError", "AuthError", "ProtocolError", "BodyTooLarge"} <= errors
    for path, src in sources.items():
        m, f = scan(src, str(path.relative_to(ROOT)), errors)
        members |= m
        free += f
    assert free == [], "codes given as strings (use ErrorCode, and list new ones in SPEC.md)"
    names = {c.name for c in ErrorCode}
    assert sorted(members - names) == []
    # the scan sees the codes the service uses (it is not looking at nothing)
    assert {"UNKNOWN_CHARACTER", "ENGINE_UNAVAILABLE", "INVALID_REQUEST", "FRAMES_DROPPED",
            "BODY_TOO_LARGE", "TOO_SLOW", "NOT_FOUND"} <= members  # fmt: skip
    spec = spec_codes()
    assert {ErrorCode[m].value for m in members} <= set(spec)


def test_the_scan_finds_a_free_string() -> None:
    src = (
        "class BlockError(ApiError): ...\n"
        "raise ApiError(404, 'gone_fishing', 'x')\n"
        "self.error('oops', 'y', None)\n"
        "bye(code='later', reason='z')\n"
        "log.error('not a code %s', x)\n"
        "Refusal(ErrorCode.FORBIDDEN, 'm', ErrorCode.POLICY)\n"
        "raise BlockError(422, 'too_late', 'a sentence is not a code')\n"
        "raise ValueError('plain')\n"
    )
    errors = error_classes([ast.parse(src)])
    assert errors == ERROR_BASES | {"BlockError"}
    members, free = scan(src, "snippet", errors)
    found = sorted(f.split(": ")[1] for f in free)
    assert found == ["'gone_fishing'", "'later'", "'oops'", "'too_late'"]
    assert members == {"FORBIDDEN", "POLICY"}
