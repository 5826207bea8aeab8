"""Import a manufacturer's hand URDF as published, so that Drake loads it and vitadrake knows its taxels.

A hand maker's URDF is usually written for ROS tools, not for Drake: STL meshes (Drake rejects them for
collision and skips them as visuals), small slips that ROS parsers forgive, joint friction that Drake
does not model. :func:`import_hand_urdf` reads such a file as it is and writes, into the cache folder, a
patched copy that Drake's ``Parser`` loads without complaint, plus a taxel layout and a hand
descriptor::

    from vitadrake.geometry.urdf_import import import_hand_urdf

    hand = import_hand_urdf("ability-hand-api/URDF/ability_hand_right_large.urdf")
    Parser(plant).AddModels(hand.model_path())
    layout = load_taxel_layout(hand.taxels_path())

What the import does to the file (each change is reported with a :class:`UrdfRepairWarning` naming
the file, the element and the attribute; nothing is changed silently):

- every ``<mesh filename>`` is resolved (relative to the URDF's folder, ``file://`` URIs,
  ``package://`` URIs, see :func:`resolve_urdf_uri`), converted to OBJ with normals in the cache
  (:func:`vitadrake.geometry.mesh_io.drake_obj_path`) and rewritten to that OBJ's absolute path; a
  ``scale`` attribute is kept, Drake applies it. (A mesh change is not warned about: it is the purpose.)
- a collision mesh that is its own convex hull up to rounding (volume within 1 % of its hull's, like
  the manufacturer's ``*-hull.STL`` files) gets ``<drake:declare_convex/>``. Point contact treats a
  ``Mesh`` as its hull anyway, but Drake's ``ComputeSignedDistanceToPoint`` on a ``Mesh`` evaluates
  the triangles and throws on some exported hulls ("FeatureNormalSet: Cannot compute an edge normal
  because the two triangles sharing the edge make a very sharp edge", PSYONIC's ``idx-F1-hull.STL``,
  which is also not watertight); as a ``Convex`` it answers.
- an ``<origin>`` attribute other than ``xyz``/``rpy`` is not URDF. ``rrpy`` (the slip in PSYONIC's
  right-hand file, joint ``fsr29``) is read as ``rpy``; any other unknown attribute is dropped. ROS
  parsers and Drake both ignore such attributes silently, which leaves that frame unrotated.
- a non-zero ``<dynamics friction>`` is dropped: MultibodyPlant does not model joint friction and
  Drake warns once per joint (twenty lines for the Ability Hand) on every load. ``damping`` is kept.
- ``<mimic>`` tags are kept. Drake turns them into coupler constraints, which only a discrete plant
  with the SAP solver honours; a continuous plant loads the file (fine for kinematics) but refuses to
  simulate it. Each mimic is also recorded in :attr:`HandDescription.coupled_joints` as
  ``coupling="linear:<multiplier>"`` (``"linear:<multiplier>:<offset>"`` for a non-zero offset).
- physically impossible inertias are only reported (:class:`UrdfImportWarning`), not changed; Drake
  then warns as well and substitutes its own.

Taxels: the links whose names match ``taxel_link_pattern`` (``re.search``) are the taxel frames,
ordered by the number the pattern's first group captures (for the Ability Hand ``fsr0`` ... ``fsr29``,
the order of the hand's FSR data). Each taxel sits at the origin of its frame with ``normal`` along
the frame's +z axis by default: in PSYONIC's files the +z axis of every ``fsrN`` frame is the outward
normal of the pad (it agrees with the outward normal of the nearest face of the distal link's hull,
cosine >= 0.89 for all 30 taxels of both hands; see tests/test_urdf_import.py). Note that the frame
origins lie 2-6 mm *inside* the hull (the sensor under the skin), not on its surface.

The output folder is ``cache_dir() / "urdf" / "<stem>-<key>"``, where the key hashes the URDF's
bytes, the referenced meshes' bytes and the import options; it is written under a temporary name and
renamed into place, so a folder that exists is complete. A second import of the same file finds it and
converts nothing (the source is still parsed, so its warnings are raised again).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import tempfile
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple
from urllib.parse import unquote, urlparse
from urllib.request import url2pathname

import numpy as np
from pydrake.common.yaml import yaml_dump_typed

from vitadrake.geometry.descriptions import CoupledJoint, HandDescription
from vitadrake.geometry.mesh_io import drake_obj_path, file_sha256, load_mesh
from vitadrake.geometry.taxel_layout import TaxelLayout, TaxelSpec, save_taxel_layout
from vitadrake.paths import cache_dir

__all__ = [
    "UrdfImportWarning",
    "UrdfRepairWarning",
    "ABILITY_HAND_COMMAND_ORDER",
    "import_hand_urdf",
    "resolve_urdf_uri",
]

# Bump when the importer's output changes, so that old cache folders are not reused.
_IMPORTER_VERSION = 2

# The Ability Hand's command order (ICD: index, middle, ring, pinky, thumb flexor, thumb rotator).
ABILITY_HAND_COMMAND_ORDER = ("index_q1", "middle_q1", "ring_q1", "pinky_q1", "thumb_q2", "thumb_q1")

_ORIGIN_ATTRIBUTES = ("xyz", "rpy")
_MOVING_JOINT_TYPES = ("revolute", "continuous")
DRAKE_NS = "http://drake.mit.edu"
# A collision mesh whose volume is within this share of its convex hull's is declared convex.
_CONVEX_VOLUME_TOLERANCE = 0.01


class UrdfImportWarning(UserWarning):
    """Something in a URDF that the importer noticed and left as it is."""


class UrdfRepairWarning(UrdfImportWarning):
    """Something in a URDF that the importer changed so that the file loads as intended."""


@dataclass
class _MeshRef:
    element: ET.Element
    where: str          # "link 'index_L2' collision 'index_mesh_coll_2'"
    filename: str       # as written in the file
    source: Path        # resolved file
    kind: str = "visual"  # or "collision"


@dataclass
class _Parsed:
    urdf_path: Path
    data: bytes
    tree: ET.ElementTree
    robot_name: str
    meshes: List[_MeshRef] = field(default_factory=list)
    repairs: List[str] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)
    taxel_links: List[str] = field(default_factory=list)
    coupled: List[CoupledJoint] = field(default_factory=list)
    actuated: List[str] = field(default_factory=list)
    root_link: str = ""
    namespaces: Dict[str, str] = field(default_factory=dict)  # prefix -> URI, as the source declares them


def import_hand_urdf(
    urdf_path,
    *,
    taxel_link_pattern: str = r"fsr(\d+)$",
    threshold: float = 150.0,
    name: Optional[str] = None,
    taxel_normal: Sequence[float] = (0.0, 0.0, 1.0),
) -> HandDescription:
    """Make a manufacturer's hand URDF loadable by Drake and describe it as a vitadrake hand.

    Args:
        urdf_path: the URDF file, as published (its meshes resolved relative to its folder).
        taxel_link_pattern: regular expression (``re.search``) picking the taxel links by name; its
            first group, if any, must capture an integer that orders them (else file order).
        threshold: raw reading above which a taxel counts as in contact, for every taxel.
        name: the hand's name; default the URDF's robot name. When given it also becomes the robot
            name of the patched URDF, i.e. the Drake model instance name.
        taxel_normal: the outward pad normal in each taxel frame (unit vector); +z for PSYONIC's
            ``fsrN`` frames.

    Returns:
        a :class:`HandDescription` whose ``model`` and ``taxels`` are the patched URDF and the taxel
        layout in the cache folder (``source_dir``), ``base_frame`` the URDF's root link,
        ``actuated_joints`` the Ability Hand command order when those six joints exist (else the
        non-mimic revolute joints in file order), ``coupled_joints`` the mimic joints.

    Raises:
        FileNotFoundError: the URDF, or a mesh it references, does not exist (the message names the
            URDF, the link and the mesh).
        ValueError: the file is not well-formed XML or not a URDF, malformed numbers, a mimic
            naming an unknown joint, or no link matches ``taxel_link_pattern``.

    Warns:
        UrdfRepairWarning: for each change made to the file (see the module docstring).
        UrdfImportWarning: for oddities left alone (impossible inertias, gaps in taxel numbers).
    """
    try:
        pattern = re.compile(taxel_link_pattern)
    except re.error as e:
        raise ValueError(f"taxel_link_pattern {taxel_link_pattern!r} is not a regular expression: {e}") from e
    threshold = float(threshold)
    if not np.isfinite(threshold):
        raise ValueError(f"threshold must be a finite number, got {threshold!r}")
    normal = np.asarray(taxel_normal, dtype=float)
    if normal.shape != (3,) or not np.all(np.isfinite(normal)) or np.linalg.norm(normal) < 1e-9:
        raise ValueError(f"taxel_normal must be a non-zero 3-vector, got {taxel_normal!r}")
    normal = normal / np.linalg.norm(normal)
    if name is not None and not str(name).strip():
        raise ValueError("name must be a non-empty string (or None for the URDF's robot name)")

    parsed = _parse(Path(urdf_path), pattern)
    for message in parsed.repairs:
        warnings.warn(message, UrdfRepairWarning, stacklevel=2)
    for message in parsed.notes:
        warnings.warn(message, UrdfImportWarning, stacklevel=2)

    hand_name = str(name) if name is not None else (parsed.robot_name or parsed.urdf_path.stem)
    options = {
        "importer": _IMPORTER_VERSION,
        "taxel_link_pattern": taxel_link_pattern,
        "threshold": threshold,
        "name": name,
        "taxel_normal": [float(v) for v in normal],
    }
    key = _cache_key(parsed, options)
    stem = parsed.urdf_path.stem
    out_dir = cache_dir() / "urdf" / f"{stem}-{key}"
    files = {"model": f"{stem}.urdf", "taxels": f"{stem}_taxels.yaml", "hand": f"{stem}_hand.yaml"}

    description = HandDescription(
        name=hand_name,
        model=files["model"],
        taxels=files["taxels"],
        base_frame=parsed.root_link,
        actuated_joints=list(parsed.actuated),
        coupled_joints=list(parsed.coupled),
    )
    layout = TaxelLayout(
        sensor=f"{parsed.robot_name or stem} taxel links /{taxel_link_pattern}/",
        units="raw",
        taxels=[
            TaxelSpec(name=link, frame=link, position=[0.0, 0.0, 0.0], normal=[float(v) for v in normal],
                      threshold=threshold)
            for link in parsed.taxel_links
        ],
    )

    if not _cache_complete(out_dir, files):
        _write_output(parsed, out_dir, files, description, layout, name)
    description.source_dir = str(out_dir)
    return description


def resolve_urdf_uri(filename: str, urdf_dir: Path) -> Tuple[Optional[Path], List[Path]]:
    """Resolve a URDF ``filename`` attribute to an existing file.

    Accepts a path relative to the URDF's folder, an absolute path, ``file:///abs/path`` (or
    ``file://rel/path``, read relative to the URDF's folder) and ``package://<pkg>/<rest>``, where
    ``<pkg>`` is found as a folder named ``<pkg>`` or holding a ``package.xml`` with that ``<name>``
    among the URDF's folder and its ancestors, then under each entry of ``$ROS_PACKAGE_PATH``, and
    finally (manufacturer downloads rarely keep the package folder's name) ``<rest>`` relative to the
    URDF's folder and its parent.

    Returns ``(path or None, the candidate paths that were tried)``.
    """
    urdf_dir = Path(urdf_dir)
    tried: List[Path] = []
    if filename.startswith("package://"):
        package, _, rest = filename[len("package://"):].partition("/")
        roots: List[Path] = []
        for folder in (urdf_dir, *urdf_dir.parents):
            if folder.name == package or _package_xml_name(folder) == package:
                roots.append(folder)
        for entry in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
            if entry:
                roots.append(Path(entry) if Path(entry).name == package else Path(entry) / package)
        roots += [urdf_dir, urdf_dir.parent]
        tried = [root / rest for root in roots]
    elif filename.startswith("file://"):
        parsed = urlparse(filename)
        if parsed.netloc in ("", "localhost"):
            tried = [Path(url2pathname(unquote(parsed.path)))]
        else:  # "file://meshes/a.stl": not a proper URI, but meant relative
            tried = [urdf_dir / unquote(parsed.netloc + parsed.path)]
    elif re.match(r"^[A-Za-z][A-Za-z0-9+.-]*://", filename):
        return None, []  # http:// and friends: nothing to look at locally
    else:
        path = Path(filename)
        tried = [path if path.is_absolute() else urdf_dir / path]
    for candidate in tried:
        if candidate.is_file():
            return candidate.resolve(), tried
    return None, tried


# --------------------------------------------------------------------------------------------- parse

def _parse(urdf_path: Path, pattern: "re.Pattern[str]") -> _Parsed:
    if not urdf_path.is_file():
        raise FileNotFoundError(f"hand URDF file {str(urdf_path)!r} does not exist")
    urdf_path = urdf_path.resolve()
    src = str(urdf_path)
    data = urdf_path.read_bytes()
    try:
        root = ET.fromstring(data)
        namespaces = dict(ns for _, ns in ET.iterparse(io.BytesIO(data), events=("start-ns",)))
    except ET.ParseError as e:
        raise ValueError(f"hand URDF file {src!r} is not well-formed XML: {e}") from e
    if root.tag != "robot":
        raise ValueError(f"hand URDF file {src!r} is not a URDF: its root element is <{root.tag}>, "
                         "expected <robot>")
    parsed = _Parsed(urdf_path=urdf_path, data=data, tree=ET.ElementTree(root),
                     robot_name=root.get("name", "").strip(), namespaces=namespaces)

    links = root.findall("link")
    joints = root.findall("joint")
    link_names = [link.get("name", "") for link in links]
    joint_by_name = {joint.get("name", ""): joint for joint in joints}

    _repair_origins(parsed, root)
    _repair_friction(parsed, joints)
    _check_inertias(parsed, links)
    _collect_meshes(parsed, links)
    _resolve_textures(parsed, root)

    # Mimic joints.
    for joint in joints:
        mimic = joint.find("mimic")
        if mimic is None:
            continue
        jname = joint.get("name", "")
        driver = mimic.get("joint", "")
        if driver not in joint_by_name:
            raise ValueError(f"{src!r}: joint {jname!r}: <mimic joint={driver!r}> names no joint of the file")
        multiplier = _float(mimic.get("multiplier", "1"), src, f"joint {jname!r} <mimic multiplier>")
        offset = _float(mimic.get("offset", "0"), src, f"joint {jname!r} <mimic offset>")
        coupling = f"linear:{multiplier!r}" + (f":{offset!r}" if offset != 0.0 else "")
        parsed.coupled.append(CoupledJoint(joint=jname, driver=driver, coupling=coupling))

    # Actuated joints: the Ability Hand's command order, else the non-mimic revolute joints.
    if all(j in joint_by_name and joint_by_name[j].get("type") in _MOVING_JOINT_TYPES
           for j in ABILITY_HAND_COMMAND_ORDER):
        parsed.actuated = list(ABILITY_HAND_COMMAND_ORDER)
    else:
        parsed.actuated = [j.get("name", "") for j in joints
                           if j.get("type") in _MOVING_JOINT_TYPES and j.find("mimic") is None]

    # Root link: the one link that is no joint's child.
    children = {j.find("child").get("link") for j in joints if j.find("child") is not None}
    roots = [n for n in link_names if n not in children]
    parsed.root_link = roots[0] if roots else (link_names[0] if link_names else "")
    if len(roots) > 1:
        parsed.notes.append(f"{src!r}: several links are no joint's child ({roots}); "
                            f"using {roots[0]!r} as the hand's base frame")

    # Taxel links, ordered by the captured number.
    matches = [(n, m) for n in link_names for m in [pattern.search(n)] if m]
    if not matches:
        raise ValueError(f"{src!r}: no link name matches taxel_link_pattern '{pattern.pattern}' "
                         f"(links: {link_names})")
    if pattern.groups >= 1:
        numbered = []
        for n, m in matches:
            try:
                numbered.append((int(m.group(1)), n))
            except (TypeError, ValueError):
                raise ValueError(f"{src!r}: taxel link {n!r}: taxel_link_pattern {pattern.pattern!r} "
                                 f"captured {m.group(1)!r}, expected an integer") from None
        numbers = [k for k, _ in numbered]
        if len(set(numbers)) != len(numbers):
            dup = sorted({k for k in numbers if numbers.count(k) > 1})
            raise ValueError(f"{src!r}: taxel numbers captured by {pattern.pattern!r} repeat: {dup}")
        numbered.sort()
        if [k for k, _ in numbered] != list(range(numbered[0][0], numbered[0][0] + len(numbered))):
            parsed.notes.append(f"{src!r}: taxel numbers {[k for k, _ in numbered]} are not consecutive; "
                                "taxels are ordered by number")
        parsed.taxel_links = [n for _, n in numbered]
    else:
        parsed.taxel_links = [n for n, _ in matches]
    return parsed


def _owner(elem_path: List[ET.Element]) -> str:
    """Describe where an element sits: "joint 'fsr29'" or "link 'base' visual 'palm_mesh'"."""
    parts = []
    for e in elem_path:
        if e.tag in ("link", "joint"):
            parts.append(f"{e.tag} {e.get('name', '')!r}")
        elif e.tag in ("visual", "collision", "inertial"):
            parts.append(e.tag + (f" {e.get('name')!r}" if e.get("name") else ""))
    return " ".join(parts) or "<robot>"


def _walk(root: ET.Element, tag: str):
    """Yield (element, path of ancestors) for every ``tag`` element below ``root``."""
    stack = [(root, [])]
    while stack:
        elem, path = stack.pop()
        for child in reversed(list(elem)):
            if child.tag == tag:
                yield child, path + [elem]
            stack.append((child, path + [elem]))


def _repair_origins(parsed: _Parsed, root: ET.Element) -> None:
    src = str(parsed.urdf_path)
    for origin, path in _walk(root, "origin"):
        where = _owner(path)
        for attr in [a for a in origin.attrib if a not in _ORIGIN_ATTRIBUTES]:
            value = origin.attrib.pop(attr)
            if attr == "rrpy" and "rpy" not in origin.attrib:
                origin.set("rpy", value)
                parsed.repairs.append(
                    f"{src!r}: {where}: <origin> attribute 'rrpy' is not URDF (a slip for 'rpy'); "
                    f"read it as rpy=\"{value.strip()}\". Other parsers ignore it and leave the frame unrotated.")
            else:
                parsed.repairs.append(
                    f"{src!r}: {where}: <origin> attribute {attr!r} (value {value.strip()!r}) is not URDF; dropped it.")
        for attr in _ORIGIN_ATTRIBUTES:
            if attr in origin.attrib:
                _floats(origin.get(attr), 3, src, f"{where} <origin {attr}>")


def _repair_friction(parsed: _Parsed, joints: List[ET.Element]) -> None:
    dropped = []
    for joint in joints:
        for dynamics in joint.findall("dynamics"):
            if "friction" in dynamics.attrib:
                name = joint.get("name", "")
                value = _float(dynamics.get("friction"), str(parsed.urdf_path), f"joint {name!r} <dynamics friction>")
                if value != 0.0:
                    del dynamics.attrib["friction"]
                    dropped.append(name)
    if dropped:
        parsed.repairs.append(
            f"{str(parsed.urdf_path)!r}: dropped non-zero <dynamics friction> of joints {dropped}: Drake's "
            "MultibodyPlant does not model joint friction (it would warn once per joint and ignore it); "
            "damping is kept.")


def _check_inertias(parsed: _Parsed, links: List[ET.Element]) -> None:
    src = str(parsed.urdf_path)
    for link in links:
        inertial = link.find("inertial")
        if inertial is None:
            continue
        where = f"link {link.get('name', '')!r}"
        mass_el = inertial.find("mass")
        mass = _float(mass_el.get("value", "0") if mass_el is not None else "0", src, f"{where} <mass>")
        inertia = inertial.find("inertia")
        if inertia is None:
            continue
        names = ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")
        ixx, iyy, izz, ixy, ixz, iyz = (_float(inertia.get(k, "0"), src, f"{where} <inertia {k}>") for k in names)
        matrix = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
        moments = np.sort(np.linalg.eigvalsh(matrix))
        scale = max(abs(moments).max(), 1e-30)
        valid = mass >= 0 and moments[0] >= -1e-9 * scale and moments[0] + moments[1] >= moments[2] * (1 - 1e-9)
        if not valid:
            parsed.notes.append(
                f"{src!r}: {where}: inertia is not physically possible (mass {mass}, principal moments "
                f"{moments.tolist()} must be >= 0 and satisfy the triangle inequality); left as it is, "
                "Drake will warn and substitute its own.")


def _collect_meshes(parsed: _Parsed, links: List[ET.Element]) -> None:
    src = str(parsed.urdf_path)
    for link in links:
        lname = link.get("name", "")
        for kind in ("visual", "collision"):
            for geom_owner in link.findall(kind):
                where = f"link {lname!r} {kind}" + (f" {geom_owner.get('name')!r}" if geom_owner.get("name") else "")
                for mesh in geom_owner.iter("mesh"):
                    filename = (mesh.get("filename") or "").strip()
                    if not filename:
                        raise ValueError(f"{src!r}: {where}: <mesh> has no 'filename'")
                    found, tried = resolve_urdf_uri(filename, parsed.urdf_path.parent)
                    if found is None:
                        looked = ", ".join(repr(str(t)) for t in tried) or "nothing that can be read locally"
                        raise FileNotFoundError(
                            f"hand URDF {src!r}: {where} references mesh {filename!r}, which does not "
                            f"exist (looked at {looked})")
                    parsed.meshes.append(_MeshRef(element=mesh, where=where, filename=filename, source=found,
                                                  kind=kind))


def _resolve_textures(parsed: _Parsed, root: ET.Element) -> None:
    # The patched file lives elsewhere: make texture paths absolute, drop what cannot be found.
    for texture, path in _walk(root, "texture"):
        filename = (texture.get("filename") or "").strip()
        if not filename:
            continue
        found, _ = resolve_urdf_uri(filename, parsed.urdf_path.parent)
        if found is not None:
            texture.set("filename", str(found))
        else:
            parent = path[-1]
            parent.remove(texture)
            parsed.repairs.append(f"{str(parsed.urdf_path)!r}: {_owner(path)} <texture filename={filename!r}> "
                                  "does not exist; dropped it.")


def _package_xml_name(folder: Path) -> Optional[str]:
    xml = folder / "package.xml"
    if not xml.is_file():
        return None
    try:
        name = ET.parse(xml).getroot().find("name")
    except (ET.ParseError, OSError):
        return None
    return name.text.strip() if name is not None and name.text else None


def _float(text: Optional[str], src: str, what: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{src!r}: {what}: expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"{src!r}: {what}: expected a finite number, got {text!r}")
    return value


def _floats(text: Optional[str], n: int, src: str, what: str) -> List[float]:
    parts = (text or "").split()
    if len(parts) != n:
        raise ValueError(f"{src!r}: {what}: expected {n} numbers, got {text!r}")
    return [_float(p, src, what) for p in parts]


# --------------------------------------------------------------------------------------------- write

def _cache_key(parsed: _Parsed, options: Dict) -> str:
    h = hashlib.sha256()
    h.update(parsed.data)
    h.update(b"\0" + json.dumps(options, sort_keys=True).encode())
    for source in sorted({str(m.source) for m in parsed.meshes}):
        h.update(b"\0" + file_sha256(source).encode())
    return h.hexdigest()[:16]


def _cache_complete(out_dir: Path, files: Dict[str, str]) -> bool:
    if not all((out_dir / f).is_file() for f in files.values()):
        return False
    try:  # the converted meshes live in the shared OBJ cache; someone may have cleaned it
        root = ET.parse(out_dir / files["model"]).getroot()
    except ET.ParseError:
        return False
    return all(Path(m.get("filename", "")).is_file() for m in root.iter("mesh"))


def _is_convex(obj_path: Path) -> bool:
    """A mesh that is its own convex hull, up to rounding (hull meshes as CAD tools export them)."""
    try:
        mesh = load_mesh(obj_path)
        hull_volume = mesh.convex_hull.volume
    except Exception:  # qhull fails on flat or degenerate meshes: those are not solids to declare convex
        return False
    return hull_volume > 0 and abs(hull_volume - abs(mesh.volume)) <= _CONVEX_VOLUME_TOLERANCE * hull_volume


def _write_output(parsed: _Parsed, out_dir: Path, files: Dict[str, str], description: HandDescription,
                  layout: TaxelLayout, name: Optional[str]) -> None:
    converted: Dict[Path, Path] = {}
    for ref in parsed.meshes:
        if ref.source not in converted:
            try:
                converted[ref.source] = drake_obj_path(ref.source)
            except (ValueError, FileNotFoundError) as e:
                raise type(e)(f"hand URDF {str(parsed.urdf_path)!r}: {ref.where}: mesh {ref.filename!r}: {e}") from e
        ref.element.set("filename", str(converted[ref.source]))
        if ref.kind == "collision" and not ref.element.findall(f"{{{DRAKE_NS}}}declare_convex") \
                and _is_convex(converted[ref.source]):
            ET.SubElement(ref.element, f"{{{DRAKE_NS}}}declare_convex")

    root = parsed.tree.getroot()
    if name is not None:
        root.set("name", str(name))
    note = [f" Generated by vitadrake.geometry.urdf_import from {str(parsed.urdf_path)!r}",
            f" (sha256 {hashlib.sha256(parsed.data).hexdigest()}). Meshes converted to OBJ with normals."]
    note += [" Repair: " + r for r in parsed.repairs]
    root.insert(0, ET.Comment(("\n".join(note) + "\n").replace("--", "- -")))
    ET.indent(parsed.tree, space="  ")
    # Keep the source's namespace prefixes (Drake matches "drake:" literally) instead of ns0, ns1, ...
    for prefix, uri in {**parsed.namespaces, "drake": DRAKE_NS}.items():
        if prefix and not re.fullmatch(r"ns\d+", prefix):
            ET.register_namespace(prefix, uri)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        parsed.tree.write(tmp / files["model"], encoding="utf-8", xml_declaration=True)
        save_taxel_layout(layout, tmp / files["taxels"])
        (tmp / files["hand"]).write_text(yaml_dump_typed(description))
        try:
            os.rename(tmp, out_dir)
        except OSError:
            if _cache_complete(out_dir, files):
                return  # another process finished first: theirs is the same
            shutil.rmtree(out_dir, ignore_errors=True)  # an incomplete folder left by hand
            os.rename(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
