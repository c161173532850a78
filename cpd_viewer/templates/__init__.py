"""Making and checking fastener templates (the format itself: ``cpd_viewer.template``).

Compute modules (no file I/O):

- ``meshes``: CAD meshes to the template frame (units, axis mappings, the origin from the parts),
  even surface samples;
- ``visibility``: what the nominal camera and projector see of each part (the synthetic
  scanner's ray caster over every mesh of the assembly);
- ``tube``: the clip's bar radius and nominal centerline (a tube fit), ordering centerline
  points into one polyline;
- ``cad``: a template from part meshes (visible part points, the centerline, regions fitted to
  the parts with explicit ``Margins``);
- ``scan_route``: a template from a reference scan (its pose found, its parts and centerline
  measured);
- ``check``: the template check of scans (pass / warn / fail with reasons);
- ``edit``: moving and growing a region by hand (the app's Template tab).

File edges: ``mesh_io`` (mesh files, frames, polylines), ``report`` (loading the scans of a
check, ``report.json`` / ``report.md`` / crop images), ``synth_cad`` (mesh files of a synthetic
fastener family, for tests and the shipped templates). The command: ``cpd-viewer template``
(``cpd_viewer/commands/template.py``). Submodules are imported where used (trimesh, open3d and
matplotlib are heavy).
"""
