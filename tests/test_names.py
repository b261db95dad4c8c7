"""Each protocol and contract name is defined once: no production module spells one out again.

Cheap (the source is parsed, nothing runs): the production packages' syntax trees are searched for the
values that belong to one home module. Strings in docstrings and comments are prose and not looked at;
tests may keep literals where they assert the contract as a user sees it.
"""

from __future__ import annotations

import ast
import functools
import sys
from pathlib import Path

import pytest

from armbridge.drivers import armlink, names

ROOT = Path(__file__).resolve().parents[1]
PRODUCTION = ("bridge", "drivers", "firmware_sim")
GENERATED = {"drivers/armlink.py"}  # mavgen's output (tests/test_dialect.py checks it against the XML)


@functools.cache
def _trees() -> dict[str, ast.Module]:
    out = {}
    for pkg in PRODUCTION:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel not in GENERATED:
                out[rel] = ast.parse(path.read_text(), rel)
    return out


def _int(node) -> int | None:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and _int(node.operand) is not None:
        return -_int(node.operand)
    return node.value if isinstance(node, ast.Constant) and type(node.value) is int else None


@functools.cache
def _all_nodes() -> list[tuple[str, ast.AST]]:
    return [(rel, node) for rel, tree in _trees().items() for node in ast.walk(tree)]


def _nodes(home: str):
    """(module, node) for every node of every production module but `home`."""
    return ((rel, node) for rel, node in _all_nodes() if rel != home)


def _where(rel: str, node) -> str:
    return f"{rel}:{node.lineno}"


def _docstring_ids() -> set[int]:
    """The string constants that are docstrings (prose, not looked at)."""
    return {id(n.body[0].value) for _, n in _all_nodes()
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}


# ---- component ids: drivers/names.py ----------------------------------------------------------------
ID_HOME = "drivers/names.py"
ID_PAIRS = {tuple(c) for c in names.COMPONENTS.values()}
ID_NAMES = ("sysid", "compid", "system", "component")
ID_KEYWORDS = {"source_system", "source_component", "srcSystem", "srcComponent", "target_system",
               "target_component", "sysid", "compid"}


def test_component_ids_are_the_dialects():
    """The compids are the MAV_COMP_ID_* the docs name (docs/interfaces.md), every sysid a valid one."""
    assert names.MOTOR_CONTROLLER.compid == armlink.MAV_COMP_ID_AUTOPILOT1
    assert names.TRANSDUCER_BOARD.compid == armlink.MAV_COMP_ID_PERIPHERAL
    assert names.HOST.compid == armlink.MAV_COMP_ID_ONBOARD_COMPUTER
    assert names.GROUND_STATION.compid == armlink.MAV_COMP_ID_MISSIONPLANNER
    assert names.CLI.compid == armlink.MAV_COMP_ID_USER1
    assert all(1 <= c.sysid <= 255 for c in names.COMPONENTS.values())
    assert len(ID_PAIRS) == len(names.COMPONENTS)
    # a plain tuple to everything that compares or hashes it (peers dicts, header sources, TOML lists)
    assert names.HOST == (1, 191) and {(1, 191): "x"}[names.HOST] == "x" and repr(names.HOST) == "(1, 191)"


def _id_redefinitions() -> list[str]:
    found = []
    for rel, node in _nodes(ID_HOME):
        if isinstance(node, ast.Tuple) and len(node.elts) == 2:
            pair = tuple(_int(e) for e in node.elts)
            if pair in ID_PAIRS:
                found.append(f"{_where(rel, node)} the id pair {pair}")
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            spelled = [t.id for target in targets for t in ast.walk(target) if isinstance(t, ast.Name)
                       and any(k in t.id.lower() for k in ID_NAMES)]
            values = node.value.elts if isinstance(node.value, ast.Tuple) else [node.value]
            if spelled and any(_int(v) for v in values):
                found.append(f"{_where(rel, node)} {spelled[0]} = a number")
        elif isinstance(node, ast.keyword) and node.arg in ID_KEYWORDS and _int(node.value):
            found.append(f"{_where(rel, node.value)} {node.arg}={_int(node.value)}")
        elif isinstance(node, ast.Attribute) and node.attr.startswith("MAV_COMP_ID_"):
            found.append(f"{_where(rel, node)} {node.attr}")
    return sorted(found)


def test_component_ids_are_defined_once():
    """Every (sysid, compid) comes from armbridge.drivers.names: no id pair, `*SYSID = 1`, `source_system=1` or
    MAV_COMP_ID_* anywhere else in bridge/, drivers/ or firmware_sim/."""
    assert _id_redefinitions() == []


def test_the_id_check_sees_a_redefinition(monkeypatch):
    """The check above can fail: a module defining an id again is reported, with its line."""
    tree = ast.parse("TRANSDUCER = (1, 158)\nHOST_SYSID, HOST_COMPID = 1, 191\nopen(u, source_component=1)\n")
    monkeypatch.setattr(sys.modules[__name__], "_all_nodes", lambda: [("bridge/x.py", n) for n in ast.walk(tree)])
    assert _id_redefinitions() == ["bridge/x.py:1 the id pair (1, 158)", "bridge/x.py:2 HOST_SYSID = a number",
                                   "bridge/x.py:2 the id pair (1, 191)", "bridge/x.py:3 source_component=1"]


# ---- movement types: armbridge.drivers.names.MovementType (armbridge.synergy exports it) ---------------------------
MODE_HOME = "drivers/names.py"
MODE_NAMES = {m.name for m in names.MovementType}


def test_movement_types_are_the_selectors():
    """MovementType is ARM_SELECTOR, value for value and name for name, and armbridge.synergy's own."""
    from armbridge import synergy

    selector = {k[len("ARM_SELECTOR_"):]: v for k, v in vars(armlink).items()
                if k.startswith("ARM_SELECTOR_") and not k.endswith("ENUM_END")}
    assert {m.name: m.value for m in names.MovementType} == selector
    assert synergy.MovementType is names.MovementType


def _mode_redefinitions() -> list[str]:
    found = []
    docstrings = _docstring_ids()
    for rel, node in _nodes(MODE_HOME):
        if isinstance(node, ast.Constant) and node.value in MODE_NAMES and id(node) not in docstrings:
            found.append(f"{_where(rel, node)} the string {node.value!r}")
        elif isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            spelled = [t.id for target in targets for t in ast.walk(target) if isinstance(t, ast.Name)
                       and t.id.removeprefix("M_") in MODE_NAMES | {"FIXED"}]
            values = node.value.elts if isinstance(node.value, ast.Tuple) else [node.value]
            if spelled and any(_int(v) is not None for v in values):
                found.append(f"{_where(rel, node)} {spelled[0]} = a number")
        elif isinstance(node, ast.ClassDef) and node.name == "MovementType":
            found.append(f"{_where(rel, node)} class MovementType")
    return sorted(found)


def test_movement_types_are_defined_once():
    """No module but drivers/names.py names a movement type by its string or number: no "TANGENTIAL",
    no `STOP, TANGENTIAL, ... = 0, 1, ...`, no second MovementType class."""
    assert _mode_redefinitions() == []


def test_the_mode_check_sees_a_redefinition(monkeypatch):
    tree = ast.parse('"""TANGENTIAL in prose is fine"""\nM_STOP, M_FIXED = 0, 3\nNAMES = {1: "TANGENTIAL"}\n')
    monkeypatch.setattr(sys.modules[__name__], "_all_nodes", lambda: [("bridge/x.py", n) for n in ast.walk(tree)])
    assert _mode_redefinitions() == ["bridge/x.py:2 M_STOP = a number", "bridge/x.py:3 the string 'TANGENTIAL'"]


# ---- topic names: bridge/topics.py ------------------------------------------------------------------
TOPIC_HOME = "bridge/topics.py"


def _topic_roots() -> set[str]:
    from armbridge import topics

    return {"/" + t.split("/")[1] for t in [*topics.SCHEMAS, topics.MAVLINK_RX_PREFIX, topics.MAVLINK_TX_PREFIX]}


def _topic_literals() -> list[str]:
    roots, docstrings = _topic_roots(), _docstring_ids()
    found = []
    for rel, node in _nodes(TOPIC_HOME):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            v = node.value
            if any(v == r or v.startswith(r + "/") for r in roots):
                found.append(f"{_where(rel, node)} {v!r}")
    return sorted(found)


def test_topic_names_are_defined_once():
    """No production module spells a topic (or a topic prefix or pattern: "/mavlink/rx/", "/mavlink/*")
    out: each comes from armbridge.topics. Prose (docstrings, comments) may name them."""
    assert _topic_literals() == []


def test_the_topic_check_sees_a_literal(monkeypatch):
    tree = ast.parse('"""writes /bridge/state"""\nrec.write("/bridge/state", t, d)\nt = f"/mavlink/tx/{link}"\n'
                     'x = "/tfx"\n')
    monkeypatch.setattr(sys.modules[__name__], "_all_nodes", lambda: [("bridge/x.py", n) for n in ast.walk(tree)])
    assert _topic_literals() == ["bridge/x.py:2 '/bridge/state'", "bridge/x.py:3 '/mavlink/tx/'"]


# ---- frame headers: armbridge.drivers.codec.parse_header / parse_signature ------------------------------------
HEADER_HOME = "drivers/codec.py"
#: firmware_sim frames with its own code on purpose (docs/interfaces.md, "Host/simulator boundary").
HEADER_EXEMPT = ("firmware_sim/",)
HEADER_CONSTANTS = {"PROTOCOL_MARKER_V1", "PROTOCOL_MARKER_V2", "MAVLINK_IFLAG_SIGNED", "MAVLINK_SIGNATURE_BLOCK_LEN"}
MARKERS = {0xFD, 0xFE}
SIGNATURE_OFFSETS = {-13, -12, -6}  # link id, timestamp, signature: counted from a signed frame's end


def _header_parsing() -> list[str]:
    found = []
    for rel, node in _nodes(HEADER_HOME):
        if rel.startswith(HEADER_EXEMPT):
            continue
        if isinstance(node, ast.Attribute) and node.attr in HEADER_CONSTANTS:
            found.append(f"{_where(rel, node)} {node.attr}")
        elif isinstance(node, ast.Compare) and any(_int(c) in MARKERS for c in [node.left, *node.comparators]):
            found.append(f"{_where(rel, node)} a comparison with a start marker")
        elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.LShift) and isinstance(node.left, ast.Subscript) \
                and _int(node.left.slice) in (8, 9):
            found.append(f"{_where(rel, node)} a message id assembled from header bytes")
        elif isinstance(node, ast.Subscript):
            s = node.slice
            bounds = [s.lower, s.upper] if isinstance(s, ast.Slice) else [s]
            if any(b is not None and _int(b) in SIGNATURE_OFFSETS for b in bounds):
                found.append(f"{_where(rel, node)} the signature block read by offset")
    return sorted(found)


def test_frame_headers_are_parsed_in_one_place():
    """Outside drivers/codec.py no host module reads a MAVLink header by hand: no start-marker
    comparison, no incompat-flag or signature constant, no msgid built from bytes 7..9, no signature
    block read at -13/-12/-6 (firmware_sim/ keeps its own framing on purpose)."""
    assert _header_parsing() == []


def test_the_header_check_sees_hand_parsing(monkeypatch):
    tree = ast.parse("signed = data[0] == 0xFD and data[2] & al.MAVLINK_IFLAG_SIGNED\n"
                     "msgid = d[7] | d[8] << 8 | d[9] << 16\nstream = (msgbuf[-13], s, c)\n")
    monkeypatch.setattr(sys.modules[__name__], "_all_nodes", lambda: [("bridge/x.py", n) for n in ast.walk(tree)])
    assert _header_parsing() == ["bridge/x.py:1 MAVLINK_IFLAG_SIGNED", "bridge/x.py:1 a comparison with a start marker",
                                 "bridge/x.py:2 a message id assembled from header bytes",
                                 "bridge/x.py:2 a message id assembled from header bytes",
                                 "bridge/x.py:3 the signature block read by offset"]
