"""Camera perception (issue 5): the roadside camera model and its road-plane calibration
(camera.py); the synthetic camera that renders the SUMO twin is sim/render.py."""
