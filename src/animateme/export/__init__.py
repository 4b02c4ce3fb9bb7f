"""animateme.export: renders (numpy z-buffer), videos (MP4/GIF), per-frame meshes, animated GLB
(morph targets) and an HTML index. Submodules are imported lazily by their users:
``from animateme.export.render import render_meshes``."""
