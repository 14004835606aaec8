"""BEV detection with the Hybrid-depth image encoder (BEVDet on nuScenes-format data).

``hybriddepth.bev.devkit`` runs the nuscenes-devkit's detection evaluation; the procedural world
in the nuScenes layout is ``hybriddepth.data.synthetic.nuscenes`` (``hybrid-depth
synth-nuscenes``).
"""
