"""Taxel layouts: where each touch sensor sits on a hand, as data.

A layout is a YAML file loaded with Drake's ``yaml_load_typed``, so a typo in a field name is an
error naming the field. Another hand or sensor is a new file, not new code::

    sensor: psyonic_fsr          # free-form name of the sensor type
    units: raw_12bit             # what the raw readings are
    taxels:                      # in the order of the hand's own sensor data
      - name: fsr0
        frame: index_L2          # a body or frame of the hand's model
        position: [0.029, -0.017, -0.004]   # taxel centre in that frame, metres
        normal: [0, -1, 0]       # outward unit normal of the pad in that frame
        threshold: 200           # raw reading above which the taxel counts as in contact
"""



import dataclasses
from pathlib import Path
from typing import List

import numpy as np
from pydrake.common.yaml import yaml_load_typed


@dataclasses.dataclass
class TaxelSpec:
    name: str = ""
    frame: str = ""
    position: List[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    normal: List[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.0])
    threshold: float = 100.0


@dataclasses.dataclass
class TaxelLayout:
    sensor: str = ""
    units: str = "raw"
    taxels: List[TaxelSpec] = dataclasses.field(default_factory=list)

    def __len__(self) -> int:
        return len(self.taxels)

    @property
    def names(self) -> "list[str]":
        return [t.name for t in self.taxels]

    @property
    def thresholds(self) -> np.ndarray:
        return np.array([t.threshold for t in self.taxels], dtype=float)

    def positions(self) -> np.ndarray:
        """Taxel centres in their own frames, shape (N, 3)."""
        return np.array([t.position for t in self.taxels], dtype=float).reshape(-1, 3)

    def normals(self) -> np.ndarray:
        """Unit normals in their own frames, shape (N, 3)."""
        return np.array([t.normal for t in self.taxels], dtype=float).reshape(-1, 3)

    def validate(self, source: str = "taxel layout") -> None:
        if not self.taxels:
            raise ValueError(f"{source}: 'taxels' is empty; expected at least one taxel")
        names = self.names
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"{source}: taxel names must be unique; repeated: {dup}")
        for t in self.taxels:
            if not t.frame:
                raise ValueError(f"{source}: taxel {t.name!r} has no 'frame'")
            if len(t.position) != 3 or not np.all(np.isfinite(t.position)):
                raise ValueError(f"{source}: taxel {t.name!r} 'position' must be 3 finite numbers, got {t.position}")
            n = np.asarray(t.normal, dtype=float)
            if n.shape != (3,) or not np.all(np.isfinite(n)) or abs(np.linalg.norm(n) - 1.0) > 1e-3:
                raise ValueError(f"{source}: taxel {t.name!r} 'normal' must be a unit 3-vector, got {t.normal}")
            if not np.isfinite(t.threshold):
                raise ValueError(f"{source}: taxel {t.name!r} 'threshold' must be finite, got {t.threshold}")


def load_taxel_layout(path: "str | Path") -> TaxelLayout:
    """Load and validate a taxel layout YAML file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"taxel layout file {str(path)!r} does not exist")
    layout = yaml_load_typed(schema=TaxelLayout, filename=str(path))
    layout.validate(source=str(path))
    return layout


def save_taxel_layout(layout: TaxelLayout, path: "str | Path") -> None:
    from pydrake.common.yaml import yaml_dump_typed

    layout.validate(source=str(path))
    Path(path).write_text(yaml_dump_typed(layout))
