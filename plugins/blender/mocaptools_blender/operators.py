"""The add-on's operators: import a placement template, import animation curves.

Both run headless too: ``bpy.ops.mocaptools.import_curves(filepath=...)``,
``bpy.ops.mocaptools.import_template(filepath=..., face="sample")``.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper
from mathutils import Matrix, Vector

from .files import AddonError, Template, curves_info, load_template, scene_rate, to_blender

#: A template position further than this from the selected mesh's surface point is reported.
POSITION_TOLERANCE = 1e-3


# ---------------------------------------------------------------------------
# actions (Blender 4.2 legacy actions and 4.4+ layered/slotted actions)


def action_fcurves(action: bpy.types.Action, slot=None) -> list:
    """The F-curves of ``action`` (of one slot when given), whatever the action API version."""
    layers = getattr(action, "layers", None)
    if layers:
        curves = []
        for layer in layers:
            for strip in layer.strips:
                bags = [strip.channelbag(slot)] if slot is not None else list(strip.channelbags)
                for bag in bags:
                    if bag is not None:
                        curves.extend(bag.fcurves)
        return curves
    return list(getattr(action, "fcurves", ()))


def shape_key_action(obj: bpy.types.Object):
    """(action, its F-curves) animating the shape keys of mesh object ``obj``, or (None, [])."""
    key = obj.data.shape_keys if obj.type == "MESH" else None
    ad = key.animation_data if key is not None else None
    if ad is None or ad.action is None:
        return None, []
    curves = action_fcurves(ad.action, getattr(ad, "action_slot", None))
    return ad.action, [fc for fc in curves if fc.data_path.startswith("key_blocks[")]


def key_range(curves: list) -> tuple[float, float]:
    """First and last keyed frame over F-curves."""
    frames = [kp.co.x for fc in curves for kp in fc.keyframe_points]
    return min(frames), max(frames)


def _scale_keys(curves: list, factor: float) -> None:
    """Multiply every key time (and its handles) by ``factor``."""
    for fc in curves:
        for kp in fc.keyframe_points:
            kp.co.x *= factor
            kp.handle_left.x *= factor
            kp.handle_right.x *= factor
        fc.update()


# ---------------------------------------------------------------------------
# curves


class MOCAPTOOLS_OT_import_curves(bpy.types.Operator, ImportHelper):
    """Import a facial animation written by `mocaptools curves convert ... --rig` (glTF morph-target weights)"""

    bl_idname = "mocaptools.import_curves"
    bl_label = "Import mocaptools curves glTF"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb;*.gltf", options={"HIDDEN"})
    set_frame_range: BoolProperty(
        name="Set scene frame range",
        description="Make the scene's start and end frames those of the animation",
        default=True,
    )

    def execute(self, context):
        try:
            info = curves_info(self.filepath)
        except AddonError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        scene = context.scene
        # Blender's glTF importer turns key times into frames with the scene rate: set it first.
        if info.fps is not None:
            scene.render.fps, scene.render.fps_base = scene_rate(info.fps)
        else:
            self.report({"WARNING"}, f"{info.path}: no fps in the animation extras; keeping the scene's "
                                     f"{scene.render.fps / scene.render.fps_base:g} fps")
        before = set(bpy.data.objects)
        result = bpy.ops.import_scene.gltf(filepath=str(info.path))
        if "FINISHED" not in result:
            self.report({"ERROR"}, f"{info.path}: Blender's glTF importer did not finish ({', '.join(result)})")
            return {"CANCELLED"}
        animated = [(o, *shape_key_action(o)) for o in bpy.data.objects if o not in before and o.type == "MESH"]
        animated = [(o, a, fcs) for o, a, fcs in animated if a is not None and fcs]
        if not animated:
            self.report({"ERROR"}, f"{info.path}: expected a shape-key animation after import, found none")
            return {"CANCELLED"}
        # A whole avatar animates its face, eyes and teeth: the face is the node the file names first
        # (Blender puts a skinned mesh under an empty of the node's name), else the mesh with its shape names.
        named = [t for t in animated if info.node in (t[0].name, getattr(t[0].parent, "name", None))]
        exact = [t for t in animated if len(t[2]) == len(info.shape_names)
                 and set(info.shape_names) <= set(t[0].data.shape_keys.key_blocks.keys())]
        obj, action, curves = (named or exact or sorted(animated, key=lambda t: -len(t[2])))[0]
        first, last = key_range(curves)
        # Blender's glTF importer multiplies times by fps * fps_base, which is off for fractional
        # rates (29.97 = 30 / 1.001): the file's keys lie on the 1/fps grid, so snap them back to it.
        if info.frames > 1 and last > first and abs((last - first) - (info.frames - 1)) > 1e-3:
            factor = (info.frames - 1) / (last - first)
            for _, _, fcs in animated:
                _scale_keys(fcs, factor)
            first, last = key_range(curves)
        frames = int(round(last - first)) + 1
        if frames != info.frames:
            self.report({"ERROR"}, f"{info.path}: the imported action spans {frames} frames, the file has "
                                   f"{info.frames}")
            return {"CANCELLED"}
        names = set(obj.data.shape_keys.key_blocks.keys())
        missing = [n for n in info.shape_names if n not in names]
        if missing:
            self.report({"ERROR"}, f"{info.path}: shape keys {missing[:5]} were not created")
            return {"CANCELLED"}
        if self.set_frame_range:
            scene.frame_start, scene.frame_end = int(round(first)), int(round(last))
        rate = scene.render.fps / scene.render.fps_base
        others = f" (and {len(animated) - 1} more animated meshes)" if len(animated) > 1 else ""
        self.report({"INFO"}, f"{obj.name}: {len(curves)} animated shape keys, action {action.name!r}, "
                              f"frames {first:g}-{last:g} ({frames} frames at {rate:g} fps){others}")
        return {"FINISHED"}


# ---------------------------------------------------------------------------
# template


def _fits(mesh: bpy.types.Mesh, template: Template) -> str:
    """Why the markers' triangles are not this mesh's polygons ('' when they are)."""
    n = len(mesh.polygons)
    for m in template.markers:
        if not 0 <= m.triangle < n:
            return f"it has {n} polygons and marker {m.name!r} is on triangle {m.triangle}"
        poly = mesh.polygons[m.triangle]
        if poly.loop_total != 3:
            return f"its polygon {m.triangle} (marker {m.name!r}) is not a triangle"
        if m.corner is not None and m.vertex is not None and poly.vertices[m.corner] != m.vertex:
            return f"marker {m.name!r} should be on vertex {m.vertex}, polygon {m.triangle} has {tuple(poly.vertices)}"
    return ""


def _rest_coordinates(obj: bpy.types.Object) -> list[Vector]:
    """The mesh's neutral vertex positions (the reference shape key when there are shape keys)."""
    key = obj.data.shape_keys
    data = key.reference_key.data if key is not None else obj.data.vertices
    return [d.co.copy() for d in data]


class MOCAPTOOLS_OT_import_template(bpy.types.Operator, ImportHelper):
    """Import a mocaptools placement template or layout JSON as one sphere empty per marker on the face"""

    bl_idname = "mocaptools.import_template"
    bl_label = "Import mocaptools placement template"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    face: StringProperty(
        name="Face object",
        description="Mesh object the markers go on (default: the active object)",
        default="",
    )
    follow_surface: BoolProperty(
        name="Follow the skin",
        description="Parent each marker to its vertex or its triangle's three vertices, so it moves with "
                    "shape keys and deformation",
        default=True,
    )
    use_file_positions: BoolProperty(
        name="Use the file's positions",
        description="Place markers at the positions written in the template instead of on the face "
                    "mesh's triangles",
        default=False,
    )
    marker_size: FloatProperty(
        name="Marker size",
        description="Display radius of the marker spheres",
        default=0.002, min=1e-5, soft_max=0.02, unit="LENGTH", subtype="DISTANCE",
    )

    def _face(self, context):
        if self.face:
            obj = bpy.data.objects.get(self.face)
            if obj is None:
                raise AddonError(f"no object named {self.face!r}")
        else:
            obj = context.active_object
        if obj is not None and obj.type != "MESH":
            if self.face:
                raise AddonError(f"object {obj.name!r} is a {obj.type.lower()}, not a mesh")
            obj = None
        return obj

    def execute(self, context):
        try:
            template = load_template(self.filepath)
            face = self._face(context)
        except AddonError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        problem = _fits(face.data, template) if face is not None else "there is no face mesh"
        if problem and not template.has_positions:
            where = f"face mesh {face.name!r}" if face is not None else "the scene"
            self.report({"ERROR"}, f"{template.path}: cannot place the markers on {where}: {problem}, and "
                                   "the file has no positions")
            return {"CANCELLED"}
        on_surface = not problem and not self.use_file_positions
        if problem and face is not None:
            self.report({"WARNING"}, f"{face.name}: not the template's rig topology ({problem}); markers placed "
                                     "at the file's positions, not attached to the skin")
        collection = bpy.data.collections.new(f"{template.name} markers")
        context.scene.collection.children.link(collection)
        follow = self.follow_surface and not problem
        saved = (face.show_only_shape_key, face.active_shape_key_index) if face is not None else None
        if follow:
            face.show_only_shape_key, face.active_shape_key_index = True, 0  # place on the neutral face
        try:
            empties = self._place(context, template, face, collection, on_surface, follow, not problem)
        finally:
            if follow:
                face.show_only_shape_key, face.active_shape_key_index = saved
            context.view_layer.update()
        how = "following the skin" if follow else "on the surface" if on_surface else "at the file's positions"
        target = face.name if face is not None else "the scene"
        self.report({"INFO"}, f"{len(empties)} markers from {Path(template.path).name} on {target} ({how})")
        return {"FINISHED"}

    def _place(self, context, template, face, collection, on_surface, follow, fits) -> list:
        """Create the empties and put each at its marker's neutral point (local to the face)."""
        rest = _rest_coordinates(face) if fits else []
        points, far = [], []
        for m in template.markers:
            surface = None
            if fits:
                verts = face.data.polygons[m.triangle].vertices
                surface = sum((rest[v] * b for v, b in zip(verts, m.bary)), Vector((0.0, 0.0, 0.0)))
            stored = Vector(to_blender(m.position)) if m.position is not None else None
            if surface is not None and stored is not None and (surface - stored).length > POSITION_TOLERANCE:
                far.append(m.name)
            points.append(surface if on_surface else stored)
        if far:
            self.report({"WARNING"}, f"{face.name}: markers {far[:5]} lie more than "
                                     f"{POSITION_TOLERANCE * 1e3:g} mm from the template's positions "
                                     "(another actor or an edited mesh)")
        empties = []
        for m, p in zip(template.markers, points):
            e = bpy.data.objects.new(m.name, None)
            e.empty_display_type = "SPHERE"
            e.empty_display_size = self.marker_size
            e["mocaptools_triangle"] = m.triangle
            e["mocaptools_bary"] = list(m.bary)
            e["mocaptools_role"] = m.role
            if m.mirror:
                e["mocaptools_mirror"] = m.mirror
            collection.objects.link(e)
            if face is not None:
                e.parent = face
                if follow:
                    verts = tuple(face.data.polygons[m.triangle].vertices)
                    if m.corner is not None:
                        e.parent_type, e.parent_vertices = "VERTEX", (verts[m.corner], 0, 0)
                    else:
                        e.parent_type, e.parent_vertices = "VERTEX_3", verts
            e.location = p
            empties.append(e)
        if follow:
            # A vertex parent's frame comes from the evaluated mesh: read it, then offset into it.
            for e in empties:
                e.location = (0.0, 0.0, 0.0)
            context.view_layer.update()
            for e, p in zip(empties, points):
                frame = e.matrix_world.copy()
                e.matrix_basis = frame.inverted_safe() @ Matrix.Translation(face.matrix_world @ p)
        return empties


# ---------------------------------------------------------------------------
# registration


def menu_import(self, context):
    self.layout.operator(MOCAPTOOLS_OT_import_template.bl_idname, text="mocaptools placement template (.json)")
    self.layout.operator(MOCAPTOOLS_OT_import_curves.bl_idname, text="mocaptools curves glTF (.glb/.gltf)")


CLASSES = (MOCAPTOOLS_OT_import_curves, MOCAPTOOLS_OT_import_template)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
