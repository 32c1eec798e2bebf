"""glTF 2.0 (``.glb`` / ``.gltf``): blendshape rigs as morph targets, curves as animations.

A face rig is a mesh whose primitives carry morph targets (POSITION deltas),
named in ``mesh.extras.targetNames`` (the convention Blender, three.js and
Babylon.js share). Weight curves travel as an animation channel with path
``weights``: the file then plays in Blender, Unreal, Unity or three.js.

Reading parses the container directly (GLB chunks, data URIs, external
``.bin``) and decodes accessors with :func:`numpy.frombuffer`-style views, so
a 7.5 MB ICT rig loads in tens of milliseconds and every malformed file gives
one line naming the problem. It handles what real exports contain: several
meshes (the face is the one whose targets move the most surface, or ``mesh=``), several
primitives, node transforms, interleaved/strided views, sparse accessors,
normalized integers and ``KHR_mesh_quantization``. Writing builds the
document with :mod:`pygltflib`'s schema classes.
"""

from __future__ import annotations

from .. import Format
from .animation import read_curves
from .read import read_rig
from .write import write_annotated_rig, write_curves, write_rig

FORMAT = Format(
    "gltf",
    (".glb", ".gltf"),
    readers={"rig": read_rig, "curves": read_curves},
    writers={"rig": write_rig, "curves": write_curves},
)

__all__ = ["FORMAT", "read_curves", "read_rig", "write_annotated_rig", "write_curves", "write_rig"]
