"""The paper's six objects, built from robosuite's object models with instruction-matching colours."""

from __future__ import annotations

from dataclasses import dataclass

from robosuite.models.objects import BottleObject, BoxObject, BreadObject, CanObject, MilkObject, MujocoXMLObject
from robosuite.utils.mjcf_utils import CustomMaterial, find_elements

from modattn_data.contract import OBJECT_NAMES


@dataclass(frozen=True)
class ObjectInfo:
    name: str
    description: str  # what a person would call it
    grasp_height: float  # grasp point above the object's bottom, metres
    graspable_yaw_period: float | None  # symmetry of the grasp about z (None: any yaw works)


OBJECT_INFO = {
    "cube": ObjectInfo("cube", "red cube", 0.02, 1.5707963),
    "coke": ObjectInfo("coke", "Coke can (red)", 0.05, None),
    "pepsi": ObjectInfo("pepsi", "Pepsi can (blue)", 0.05, None),
    "milk": ObjectInfo("milk", "white milk carton", 0.10, 1.5707963),
    "bottle": ObjectInfo("bottle", "green glass bottle", 0.10, None),
    "bread": ObjectInfo("bread", "loaf of bread (yellow-brown)", 0.035, 3.1415926),
}


def _recolour(obj: MujocoXMLObject, rgba: str) -> MujocoXMLObject:
    """Replace the textures of an XML object's materials by a flat colour."""
    for mat in find_elements(root=obj.asset, tags="material", return_first=False) or []:
        mat.attrib.pop("texture", None)
        mat.set("rgba", rgba)
    return obj


OBJECT_FRICTION = "0.5 0.005 0.0001"  # sliding friction low enough that pushed objects slide, not tip


def _set_friction(obj: MujocoXMLObject, friction: str = OBJECT_FRICTION) -> MujocoXMLObject:
    if not isinstance(obj, MujocoXMLObject):
        return obj  # generated objects take their friction as an argument
    for geom in find_elements(root=obj.worldbody, tags="geom", return_first=False) or []:
        if geom.get("contype") != "0" or geom.get("conaffinity") != "0":
            geom.set("friction", friction)
    return obj


def make_objects() -> dict[str, MujocoXMLObject]:
    """One instance of each of the six objects, keyed by OBJECT_NAMES."""
    redwood = CustomMaterial(
        texture="WoodRed",
        tex_name="redwood",
        mat_name="cube_mat",
        tex_attrib={"type": "cube"},
        mat_attrib={"texrepeat": "1 1", "specular": "0.4", "shininess": "0.1"},
    )
    objs = {
        "cube": BoxObject(
            name="cube", size=[0.021, 0.021, 0.021], rgba=[0.8, 0.05, 0.05, 1], material=redwood,
            friction=[0.5, 0.005, 0.0001],
        ),
        "coke": CanObject(name="coke"),
        "pepsi": _recolour(CanObject(name="pepsi"), "0.05 0.2 0.75 1"),
        "milk": MilkObject(name="milk"),
        "bottle": _recolour(BottleObject(name="bottle"), "0.1 0.6 0.15 1"),
        "bread": BreadObject(name="bread"),
    }
    assert tuple(objs) == OBJECT_NAMES
    return {name: _set_friction(obj) for name, obj in objs.items()}
