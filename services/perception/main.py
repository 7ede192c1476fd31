"""Perception service: one camera's frames in, its detections and tracks out, on the bus.

One process per camera (`rampguide perception --camera-id cam2 --source rtsp://...`); several
run side by side on one machine, each publishing on its own camera's key expressions
(`cam.frame`, `cam.detections`, `cam.tracks`). The work is services/perception/pipeline.py;
this shell reads the source, paces a file like the camera it recorded, and publishes.

Sources (services/perception/sources.py): a video file, an image folder, or an RTSP/HTTP stream;
a dropped stream is reconnected with backoff and a frozen one held back, both logged and
counted. A frame the pipeline refuses is counted and skipped; the service goes on.

The camera's calibration (image -> road homography) is the site file's `camera.*` keys; another
pole of the same site is a camera file holding those keys alone (`--camera-file
deploy/sites/cameras/cam2.toml`), and a camera of another site a site file of its own
(`--site`).
"""

from __future__ import annotations

import dataclasses
import logging
import time

from rampguide import config, service
from services.perception.core import TrackerInputError

log = logging.getLogger("rampguide.perception")
SERVICE = "perception"


def build_pipeline(cfg: config.Config, weights: str | None, tracker_mode: str | None = None):
    """The site's camera pipeline: the trained detector, the tracker, calibration, road map."""
    from services.perception.camera import CameraSetup
    from services.perception.core import Tracker, TrackerParams
    from services.perception.model import Detector
    from services.perception.pipeline import CameraPipeline
    from services.perception.roadmap import RoadMap
    from services.perception.scales import ScaledDetector
    from services.perception.stabilize import Stabilizer
    from sim.arm import geometry

    setup = CameraSetup.from_site_values(cfg.site_values)
    fit = setup.fit()
    p = cfg.params
    mode = tracker_mode or p["perception.tracker_mode"]
    params = TrackerParams(mode=mode, position_point=p["perception.position_point"])
    # the detector runs at the tracker's lowest score: below it a box is no detection
    detector = Detector(weights, score_threshold=params.low_score)
    if p["perception.second_scale"] > 0:
        detector = ScaledDetector(detector, width_px=None,
                                  second_scale_min_height=p["perception.second_scale"])
    tracker = Tracker(params)
    roadmap = RoadMap.from_site(cfg.site, geometry(cfg))
    return setup, fit, CameraPipeline(setup.camera_id, detector, tracker, fit.road_from_image,
                                      roadmap, site=cfg.site.name,
                                      point_offset_m=cfg.site_values["camera.point_offset_m"],
                                      stabilizer=Stabilizer() if p["perception.stabilize"]
                                      else None,
                                      camera_xy_m=(setup.camera.x_m, setup.camera.y_m),
                                      max_range_m=cfg.site_values["camera.max_range_m"])


def main(argv: list[str] | None = None) -> int:
    ap = service.parser("rampguide perception", __doc__.splitlines()[0])
    ap.add_argument("--source", required=True,
                    help="video file, image folder, or rtsp:// / http:// stream")
    ap.add_argument("--weights", default=None, help="model weights (default: the committed)")
    ap.add_argument("--tracker-mode", default=None, help="paper or default")
    ap.add_argument("--camera-file", default=None,
                    help="another pole of the site: a camera file (deploy/sites/cameras/) "
                         "instead of the site file's camera")
    ap.add_argument("--fps", type=float, default=None,
                    help="frame rate of a file or folder (default: the container's, or 25)")
    ap.add_argument("--fast", action="store_true",
                    help="a file as fast as it can be processed, not at its frame rate")
    ap.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    args = service.parse(ap, argv)
    started = service.start(args, log)
    if started is None:
        return 2
    cfg, stop = started
    from services.perception.sources import SourceError, open_source

    try:
        if args.camera_file:
            cfg = config.with_camera(cfg, args.camera_file)
        setup, fit, pipe = build_pipeline(cfg, args.weights, args.tracker_mode)
        src = open_source(args.source, fps=args.fps, start_ns=time.time_ns())
    except (SourceError, ValueError, OSError) as err:
        log.error("%s", err)
        return 2
    log.info("perception %s: camera %s, source %s, calibration %.2f px rms over %d points",
             args.instance, setup.camera_id, args.source, fit.rms_px,
             len(setup.calibration_image_px))
    from schemas.messages import CameraFrameMeta

    bus = service.open_bus(args, SERVICE, cfg)
    cam = setup.camera_id
    calibrated_wh = (setup.camera.width_px, setup.camera.height_px)
    size_mismatch = 0
    wall0 = time.monotonic()
    t0_ns = None
    try:
        while not stop.is_set():
            frame = src.read()
            if frame is None:
                log.info("perception %s: source ended", args.instance)
                break
            if t0_ns is None:
                t0_ns = frame.t_ns
            if not args.fast and not getattr(src, "live", False):
                ahead = (frame.t_ns - t0_ns) / 1e9 - (time.monotonic() - wall0)
                if ahead > 0 and stop.wait(ahead):
                    break
            h, w = frame.image.shape[:2]
            bus.publish("cam.frame", CameraFrameMeta(t_ns=frame.t_ns, camera_id=cam,
                                                     frame_index=frame.index, width_px=w,
                                                     height_px=h), camera=cam)
            try:
                res = pipe.process(frame.image, frame.t_ns, frame.index)
            except (TrackerInputError, ValueError) as err:
                pipe.counters.bad_frames += 1
                log.warning("perception %s: frame %d refused: %s", args.instance, frame.index,
                            err)
                continue
            bus.publish("cam.detections", res.detections, camera=cam)
            if (w, h) != calibrated_wh:
                # the homography is in the calibrated image's pixels: road positions from
                # another size are wrong, so no tracks go to guidance
                size_mismatch += 1
                if size_mismatch == 1:
                    log.error("perception %s: frames from %s are %dx%d but camera %s is "
                              "calibrated at %dx%d: detections are published, tracks are not; "
                              "calibrate this camera (rampguide calibrate-camera) in a site "
                              "file of its own (--site)", args.instance, args.source, w, h, cam,
                              *calibrated_wh)
            else:
                bus.publish("cam.tracks", res.tracks, camera=cam)
            if args.max_frames is not None and pipe.counters.frames >= args.max_frames:
                break
    finally:
        src.close()
        bus.close()
        log.info("perception %s stopped: %s, size_mismatch %d; source %s; stabiliser %s",
                 args.instance, dataclasses.asdict(pipe.counters), size_mismatch,
                 dataclasses.asdict(src.counters),
                 dataclasses.asdict(pipe.stabilizer.counters) if pipe.stabilizer else "off")
    if t0_ns is None and not stop.is_set():
        log.error("perception %s: no frame of %s could be read (%d unreadable, %d read "
                  "failures): nothing was published", args.instance, args.source,
                  src.counters.bad_frames, src.counters.read_failures)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
