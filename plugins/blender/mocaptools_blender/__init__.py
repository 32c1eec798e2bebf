"""mocaptools for Blender: import placement templates and facial animation curves.

Pure bpy (Blender's Python has numpy 1.x; mocaptools needs numpy 2), so the
files are read by the small parsers in :mod:`.files`. Installs as a legacy
add-on (``bl_info``) or, in Blender 4.2+, as an extension
(``blender_manifest.toml``).
"""

bl_info = {
    "name": "mocaptools",
    "author": "mocaptools developers",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "File > Import > mocaptools placement template / mocaptools curves glTF",
    "description": "Import mocaptools marker placement templates and blendshape animation curves",
    "category": "Import-Export",
}

from . import operators  # noqa: E402  (bl_info must come first for Blender's add-on scanner)


def register() -> None:
    operators.register()


def unregister() -> None:
    operators.unregister()
