"""The hierarchy spec: which modules exist, what each attends to, and which attention layer hosts it.

The spec is the only hand-made part of the attention supervision (paper, "Data Collection and
Labelling", step b). Everything else is derived from it:

* a module's *inputs* are the tokens its register slot must attend to. An input is either another
  module's name (its register slot), or one of the input tokens ``language``, ``proprio``,
  ``image:<point>`` (the image patch that holds a labelled point, e.g. ``image:target`` or
  ``image:ee``; the per-frame patch comes from ``label.<point>_uv``).
* a module's *layer* defaults to its depth in the graph: 0 for a module with only token inputs,
  else 1 + the largest layer of the modules it reads. A module may name a later layer explicitly.
* a module's *target* (optional) is the dataset feature its decoder regresses (``label.ee_pos``,
  ...); ``action`` marks the controller.
* the curriculum order (paper Alg. 1) is the topological order by layer, controller last.

Adding modules (e.g. the appendix's OBST2D -> OBST3D, DISP2) is a change of the spec JSON only.
The spec travels inside a labelled dataset in the ``info`` of its ``label.valid`` feature
(``contract.feature_meta(features, "hierarchy")``), where LeRobot's dataset tools keep it; a dataset
that carries none uses the paper's graph (:func:`default_hierarchy`, see :func:`dataset_hierarchy`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from modattn_data.contract import (
    ACTION,
    LABEL_DISPLACEMENT,
    LABEL_EE_POS,
    LABEL_TARGET_INDEX,
    LABEL_TARGET_POS,
    feature_meta,
    uv_key,
)
from modattn_data.errors import ModAttnError

TOKEN_INPUTS = ("language", "proprio")
IMAGE_PREFIX = "image:"


class HierarchySpecError(ModAttnError, ValueError):
    """A hierarchy spec that is malformed or inconsistent."""


@dataclass
class ModuleSpec:
    name: str
    inputs: list[str]
    target: str | None = None
    layer: int | None = None
    description: str = ""


@dataclass
class HierarchySpec:
    modules: list[ModuleSpec]
    version: int = 1
    notes: str = ""
    _layers: dict[str, int] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._validate()
        self._layers = self._assign_layers()

    # -- validation ------------------------------------------------------------------------------
    def _validate(self) -> None:
        if not self.modules:
            raise HierarchySpecError("hierarchy spec has no modules")
        names = [m.name for m in self.modules]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise HierarchySpecError(f"module names must be unique; repeated: {dupes}")
        for m in self.modules:
            if not m.name or m.name in TOKEN_INPUTS or m.name.startswith(IMAGE_PREFIX):
                raise HierarchySpecError(f"invalid module name {m.name!r}")
            if not m.inputs:
                raise HierarchySpecError(f"module {m.name} has no inputs: it must attend to something")
            for inp in m.inputs:
                if inp in TOKEN_INPUTS or (inp.startswith(IMAGE_PREFIX) and len(inp) > len(IMAGE_PREFIX)):
                    continue
                if inp not in names:
                    raise HierarchySpecError(
                        f"module {m.name} reads {inp!r}, which is neither a module "
                        f"({', '.join(names)}) nor an input token (language, proprio, image:<point>)"
                    )
                if inp == m.name:
                    raise HierarchySpecError(f"module {m.name} reads itself")
        controllers = [m.name for m in self.modules if m.target == ACTION]
        if len(controllers) > 1:
            raise HierarchySpecError(f"at most one module may target 'action'; found {controllers}")

    def _assign_layers(self) -> dict[str, int]:
        by_name = {m.name: m for m in self.modules}
        layers: dict[str, int] = {}
        visiting: set[str] = set()

        def depth(name: str) -> int:
            if name in layers:
                return layers[name]
            if name in visiting:
                raise HierarchySpecError(f"the hierarchy has a cycle through {name}")
            visiting.add(name)
            m = by_name[name]
            parents = [depth(i) for i in m.inputs if i in by_name]
            natural = 1 + max(parents) if parents else 0
            if m.layer is not None:
                if m.layer < natural:
                    raise HierarchySpecError(
                        f"module {name} is placed in layer {m.layer}, but it reads modules hosted in "
                        f"layer {natural - 1}; it needs layer >= {natural}"
                    )
                natural = m.layer
            visiting.discard(name)
            layers[name] = natural
            return natural

        for m in self.modules:
            depth(m.name)
        return layers

    # -- derived views ---------------------------------------------------------------------------
    @property
    def module_names(self) -> list[str]:
        return [m.name for m in self.modules]

    def module(self, name: str) -> ModuleSpec:
        for m in self.modules:
            if m.name == name:
                return m
        raise KeyError(f"no module {name!r}; modules are {self.module_names}")

    def layer_of(self, name: str) -> int:
        return self._layers[name]

    @property
    def num_layers(self) -> int:
        return 1 + max(self._layers.values())

    @property
    def image_points(self) -> list[str]:
        """Labelled points whose image patch some module attends to (e.g. ['target', 'ee'])."""
        pts: list[str] = []
        for m in self.modules:
            for inp in m.inputs:
                if inp.startswith(IMAGE_PREFIX) and inp[len(IMAGE_PREFIX):] not in pts:
                    pts.append(inp[len(IMAGE_PREFIX):])
        return pts

    def curriculum(self) -> list[str]:
        """Order in which module losses are added (paper Alg. 1): by layer, controller last."""
        order = sorted(
            range(len(self.modules)),
            key=lambda i: (self.modules[i].target == ACTION, self._layers[self.modules[i].name], i),
        )
        return [self.modules[i].name for i in order]

    def slot_supervision(self) -> list[tuple[str, str]]:
        """(module, input-module) pairs: attention of a module's slot to each register slot it reads.

        This is the paper's rule "attention is set to 1 for register slots of all modules that have
        inbound transitions to the current module", generated from the graph.
        """
        names = set(self.module_names)
        return [(m.name, i) for m in self.modules for i in m.inputs if i in names]

    def token_supervision(self) -> list[tuple[str, str]]:
        """(module, token) pairs for the non-slot inputs: language, proprio, image:<point>."""
        names = set(self.module_names)
        return [(m.name, i) for m in self.modules for i in m.inputs if i not in names]

    # -- (de)serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "version": self.version,
            "notes": self.notes,
            "modules": [
                {**asdict(m), "layer": self._layers[m.name]} for m in self.modules
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> "HierarchySpec":
        if not isinstance(data, dict) or "modules" not in data:
            raise HierarchySpecError("hierarchy spec must be a JSON object with a 'modules' list")
        mods = []
        for raw in data["modules"]:
            unknown = set(raw) - {"name", "inputs", "target", "layer", "description"}
            if unknown:
                raise HierarchySpecError(f"unknown keys in module spec {raw.get('name')}: {sorted(unknown)}")
            mods.append(ModuleSpec(**raw))
        return cls(modules=mods, version=int(data.get("version", 1)), notes=data.get("notes", ""))

    def save(self, path: str | Path) -> None:
        """Write the spec as a JSON file (the format ``--hierarchy SPEC.json`` reads)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "HierarchySpec":
        """A spec from a JSON file, or from a dataset root (its carried spec, else the default)."""
        path = Path(path)
        if path.is_dir():
            info = path / "meta" / "info.json"
            if not info.is_file():
                raise FileNotFoundError(f"{path} is not a LeRobot dataset (no meta/info.json)")
            return dataset_hierarchy(json.loads(info.read_text()).get("features", {}))
        if not path.exists():
            raise FileNotFoundError(f"no hierarchy spec at {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise HierarchySpecError(f"{path} is not valid JSON: {e}") from e
        return cls.from_dict(data)


def dataset_hierarchy(features: dict) -> HierarchySpec:
    """The spec a dataset carries (``label.valid``'s info, written by ``modattn-data label``), else
    :func:`default_hierarchy`. `features`: meta/info.json's ``features`` (or ``meta.features``)."""
    data = feature_meta(features, "hierarchy")
    return default_hierarchy() if data is None else HierarchySpec.from_dict(data)


def default_hierarchy() -> HierarchySpec:
    """The paper's graph (Tab. tasks, Fig. modularity): LANG -> TAR2D -> TAR3D; EE2D -> EE3D;
    DISP(TAR3D, EE3D); CTRL(LANG, TAR3D, DISP)."""
    return HierarchySpec(
        modules=[
            ModuleSpec("LANG", ["language"], target=LABEL_TARGET_INDEX,
                       description="Get target object from language"),
            ModuleSpec("EE2D", ["image:ee", "proprio"], target=uv_key("ee"),
                       description="Find robot end-effector patch"),
            ModuleSpec("TAR2D", ["LANG", "image:target"], target=uv_key("target"),
                       description="Find object patch"),
            ModuleSpec("EE3D", ["EE2D"], target=LABEL_EE_POS,
                       description="Calculate end-effector position"),
            ModuleSpec("TAR3D", ["TAR2D"], target=LABEL_TARGET_POS,
                       description="Calculate object position"),
            ModuleSpec("DISP", ["TAR3D", "EE3D"], target=LABEL_DISPLACEMENT,
                       description="Find distance object to end-effector"),
            ModuleSpec("CTRL", ["LANG", "TAR3D", "DISP"], target=ACTION,
                       description="Predict robot positions for control"),
        ],
        notes="Default ModAttn hierarchy (Zhou et al., CoRL 2022).",
    )
