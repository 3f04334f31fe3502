"""Export NAVSIM / OpenScene scenes with nuPlan's 10 Hz CAM_F0 frames to uniworld's scene format.

Modules, one job each: `se2` (poses and frames), `camera` (intrinsics, resizing), `openscene`
(the NAVSIM log pickles), `nuplan_db` (the nuPlan SQLite logs), `gpkg` (the map GeoPackages),
`agents` (tracks from the 2 Hz annotations), `scene` (one scene.json and its frames),
`errors` (the one error type). `scripts/navsim_export.py` is the command line.
"""

EXPORTER_VERSION = "navsim_export.py 1"
