"""Small YAML descriptors that say what a model file is: a hand, an arm or an object.

Each descriptor sits beside its model file and is loaded with Drake's ``yaml_load_typed`` (unknown or
mistyped fields are errors naming the field). Relative paths inside a descriptor are relative to the
descriptor file itself.

Hand (e.g. ``models/hands/ability_hand_right.yaml``)::

    name: ability_hand_right
    model: ability_hand_right.urdf          # URDF or SDF
    taxels: ability_hand_right_taxels.yaml  # a taxel layout (see taxel_layout.py)
    base_frame: base                        # the frame welded to an arm flange or the world
    actuated_joints: [index_q1, middle_q1, ring_q1, pinky_q1, thumb_q2, thumb_q1]  # the hand's command order
    coupled_joints:                         # joints driven by another joint through a linkage
      - {joint: index_q2, driver: index_q1, coupling: ability_four_bar}

Arm (e.g. ``models/arms/ur5e.yaml``)::

    name: ur5e
    model: ur5e.urdf
    base_frame: base_link
    flange_frame: flange
    joints: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint, wrist_2_joint, wrist_3_joint]

Object (e.g. ``models/objects/mug/mug.yaml``)::

    name: mug
    mesh: mug.obj           # OBJ with normals, metres, origin at the object frame O
    mass: 0.25              # kg
    scale: 1.0
"""

import dataclasses
from pathlib import Path
from typing import List, Optional

from pydrake.common.yaml import yaml_load_typed


@dataclasses.dataclass
class CoupledJoint:
    joint: str = ""
    driver: str = ""
    # "ability_four_bar" (exact linkage, vitadrake.geometry.four_bar) or "linear:<multiplier>".
    coupling: str = "ability_four_bar"


@dataclasses.dataclass
class HandDescription:
    name: str = ""
    model: str = ""
    taxels: str = ""
    base_frame: str = "base"
    actuated_joints: List[str] = dataclasses.field(default_factory=list)
    coupled_joints: List[CoupledJoint] = dataclasses.field(default_factory=list)
    # Set by the loader: the folder that relative paths are resolved against.
    source_dir: Optional[str] = None

    def model_path(self) -> Path:
        return _resolve(self.source_dir, self.model, f"hand {self.name!r} model")

    def taxels_path(self) -> Path:
        return _resolve(self.source_dir, self.taxels, f"hand {self.name!r} taxel layout")


@dataclasses.dataclass
class ArmDescription:
    name: str = ""
    model: str = ""
    base_frame: str = "base_link"
    flange_frame: str = "flange"
    joints: List[str] = dataclasses.field(default_factory=list)
    source_dir: Optional[str] = None

    def model_path(self) -> Path:
        return _resolve(self.source_dir, self.model, f"arm {self.name!r} model")


@dataclasses.dataclass
class ObjectDescription:
    name: str = ""
    mesh: str = ""
    mass: float = 0.1
    scale: float = 1.0
    source_dir: Optional[str] = None

    def mesh_path(self) -> Path:
        return _resolve(self.source_dir, self.mesh, f"object {self.name!r} mesh")


def _resolve(base: Optional[str], relative: str, what: str) -> Path:
    if not relative:
        raise ValueError(f"{what}: no file given")
    path = Path(relative)
    if not path.is_absolute() and base is not None:
        path = Path(base) / path
    if not path.exists():
        raise FileNotFoundError(f"{what}: file {str(path)!r} does not exist")
    return path


def _load(schema, path):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{schema.__name__} file {str(path)!r} does not exist")
    desc = yaml_load_typed(schema=schema, filename=str(path))
    if not desc.name:
        raise ValueError(f"{str(path)!r}: 'name' is empty")
    desc.source_dir = str(path.resolve().parent)
    return desc


def load_hand_description(path) -> HandDescription:
    return _load(HandDescription, path)


def load_arm_description(path) -> ArmDescription:
    return _load(ArmDescription, path)


def load_object_description(path) -> ObjectDescription:
    desc = _load(ObjectDescription, path)
    if not desc.mass > 0:
        raise ValueError(f"{str(path)!r}: 'mass' must be positive, got {desc.mass}")
    return desc
