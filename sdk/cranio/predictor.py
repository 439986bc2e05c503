"""Predictor: photo -> faces -> skull meshes, on one model bundle.

Thread safety: a Predictor holds one ONNX Runtime session per model and no other mutable state
(the fallback detector's session is opened once, under a lock, on first use); ORT sessions are safe
to ``run()`` from several threads, so one Predictor can be shared.
"""
from __future__ import annotations

import os
import threading
import time
from typing import TYPE_CHECKING, Any, Dict, List, NamedTuple, Optional, Sequence, Union

import numpy as np

from .bundle import Bundle, skull_sd_photo
from .errors import NoFaceInScan, ScanError
from .face import FACE_MESH_POINTS, Face, Pose, iris_from_landmarks
from .image import ImageInput, load_image, prepare
from .mesh import Mesh
from .options import PredictorOptions
from .session import SessionCache
from .errors import OptionsError
from .stages import Detector, FaceFitter, Landmarker, SkullDecoder, SkullRegressor
from .stages.detector import Detections, merge_detections

if TYPE_CHECKING:
    from .person import PersonResult
    from .video import VideoResult

#: re-crop when the landmarks' eye line is further than this from the crop's rotation (degrees)
RECROP_ROLL_DEGREES = 10.0
#: at most this many re-crops per face (each from the previous landmarks, as video frames would)
MAX_RECROPS = 2

STAGES = ("decode", "prepare", "detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")


def landmarker_key(bundle: Bundle, refine_landmarks: bool) -> str:
    """The bundle model the landmarker stage runs: with refine_landmarks (MediaPipe's) the optional
    478-point attention mesh, ``landmarker_attention``, or a 478-point ``landmarker`` itself."""
    if not refine_landmarks or "landmarker_attention" not in bundle.models and any(
            t.name == "landmarks" and list(t.shape)[1:2] == [478] for t in bundle.models["landmarker"].outputs):
        return "landmarker"
    if "landmarker_attention" in bundle.models:
        return "landmarker_attention"
    from .errors import BundleError
    raise BundleError(f"{bundle.source}: refine_landmarks needs model 'landmarker_attention' (the 478-point "
                      "attention mesh), which this bundle lacks (the default bundle ships it, the mobile one "
                      "does not)")


class Predictor:
    """Use :meth:`from_bundle`. ``predict(image)`` returns a list of :class:`Face` (empty if none)."""

    def __init__(self, bundle: Bundle, options: Optional[PredictorOptions] = None):
        self.bundle = bundle
        self.options = (options or PredictorOptions()).validate()
        th = bundle.thresholds
        o = self.options
        self.score_threshold = float(o.score_threshold if o.score_threshold is not None
                                     else th.get("detection_score", 0.5))
        self.presence_threshold = float(o.presence_threshold if o.presence_threshold is not None
                                        else th.get("presence", 0.5))
        n = o.num_threads
        det_key = "detector_full" if o.full_range else "detector"
        if det_key not in bundle.models:
            from .errors import BundleError
            raise BundleError(f"{bundle.source}: full_range needs model 'detector_full', which this bundle lacks")
        #: seconds spent opening each model's session (cold-start accounting for benchmarks)
        self.load_timings: Dict[str, float] = {}
        #: the session cache (options.session_cache_dir) or None; its ``events`` say per model "hit",
        #: "miss" (written), "rewritten" (a bad entry replaced) or "off"
        self.session_cache = SessionCache(o.session_cache_dir) if o.session_cache_dir is not None else None
        sc = self.session_cache

        def timed(make, key):
            t = time.perf_counter()
            stage = make()
            self.load_timings[key] = time.perf_counter() - t
            return stage

        self.detector = timed(lambda: Detector(bundle, n, key=det_key, session_cache=sc), det_key)
        # The fallback detector (full range behind short range, when the bundle has it; the mobile one
        # does not) opens on its first use: a photo whose faces short range finds never needs it, and
        # its session is 15 % of the cold start (issue #13). Its bytes were verified with the bundle.
        self._timed = timed
        self._fallback = None
        self._fallback_wanted = not o.full_range and o.fallback and "detector_full" in bundle.models
        self._fallback_lock = threading.Lock()
        lm_key = landmarker_key(bundle, o.refine_landmarks)
        self.landmarker = timed(lambda: Landmarker(bundle, n, key=lm_key, session_cache=sc), lm_key)
        # Stages the options skip (output_face_params / output_skull False) open no session: None.
        self.face_fit = timed(lambda: FaceFitter(bundle, n, session_cache=sc), "face_fit") if o.output_face_params else None
        self.skull_regressor = timed(lambda: SkullRegressor(bundle, n, session_cache=sc), "skull_regressor") if o.output_skull else None
        self.skull_decoder = timed(lambda: SkullDecoder(bundle, n, session_cache=sc), "skull_decoder") if o.output_skull else None
        self.skull_faces = bundle.arrays["skull_faces"]
        self.skull_parts = bundle.arrays["skull_parts"]
        self.part_names = tuple(bundle.part_names)
        #: per-vertex SD (mm) of a skull predicted from a photo, or None (bundle without it); read-only
        self.skull_sd = skull_sd_photo(bundle.arrays)

    @classmethod
    def from_bundle(cls, path: Union[None, str, os.PathLike, Bundle] = None,
                    options: Optional[PredictorOptions] = None, **option_kwargs: Any) -> "Predictor":
        """Load a bundle (None = the embedded default) and open its sessions.

        Options come as a :class:`PredictorOptions` or as keyword arguments (``max_faces=3``), not both.
        """
        if options is not None and option_kwargs:
            raise TypeError("give either options=PredictorOptions(...) or keyword options, not both")
        if options is None:
            options = PredictorOptions(**option_kwargs)
        bundle = path if isinstance(path, Bundle) else Bundle.load(path)
        return cls(bundle, options)

    # -- photo -----------------------------------------------------------------------------------
    def predict(self, image: ImageInput, timings: Optional[Dict[str, float]] = None) -> List[Face]:
        """Faces in ``image`` (path, encoded bytes, or HxWx3 uint8 RGB array), best score first.

        ``timings``, if given, is filled with seconds per stage (see ``STAGES``: decode = reading the
        file/bytes, prepare = the huge-image downscale) for benchmarking.
        """
        t = time.perf_counter()
        rgb = load_image(image)
        if timings is not None:
            _lap(timings, "decode", t)
        return self.predict_rgb(rgb, timings)

    def predict_rgb(self, rgb: np.ndarray, timings: Optional[Dict[str, float]] = None) -> List[Face]:
        """Like :meth:`predict` for an already converted ``uint8 [H, W, 3]`` RGB array."""
        tm: Dict[str, float] = timings if timings is not None else {}
        clock = time.perf_counter
        t = clock()
        graph_image, k = prepare(rgb)  # contract: integer downscale of huge images (identity otherwise)
        t = _lap(tm, "prepare", t)

        det = self.detect(graph_image)
        t = _lap(tm, "detector", t)
        if len(det) == 0:
            return []

        lm = self.landmarks(graph_image, det.rois)
        t = _lap(tm, "landmarker", t)
        keep = np.nonzero(lm.presence >= self.presence_threshold)[0]
        if len(keep) == 0:
            return []
        landmarks = lm.landmarks[keep]
        presence = lm.presence

        # face_fit runs on the graph image's pixels; translation and scale are mapped back with k below.
        # Stages the options skip leave their outputs None (landmarks bitwise the same either way).
        fit = coeffs = vertices = None
        if self.face_fit is not None:
            fit = self.face_fit.run(landmarks[:, :FACE_MESH_POINTS])  # 478-point bundles: the iris is not fitted
            t = _lap(tm, "face_fit", t)
        if self.skull_regressor is not None:
            coeffs = self.skull_regressor.run(fit["shape"], self.options.sex_value)
            t = _lap(tm, "skull_regressor", t)
            vertices = self.skull_decoder.run(coeffs, fit["jaw"], fit["shape"])
            t = _lap(tm, "skull_decoder", t)

        kf = np.float32(k)
        faces = []
        for j, i in enumerate(keep):
            params = None
            if fit is not None:
                params = {name: np.asarray(fit[name][j], np.float32).reshape(-1) for name in fit}
                if k != 1:  # contract: image-space outputs scaled by k (float32) into original pixels
                    params["translation"] = params["translation"] * kf
                    params["scale"] = params["scale"] * kf
            face_lm = landmarks[j] * kf if k != 1 else landmarks[j].copy()
            faces.append(Face(
                box=det.boxes[i] * kf if k != 1 else det.boxes[i].copy(),
                score=float(det.scores[i]),
                keypoints=det.keypoints[i] * kf if k != 1 else det.keypoints[i].copy(),
                landmarks=face_lm,
                iris=iris_from_landmarks(face_lm),
                presence=float(presence[i]),
                detector=det.sources[i],
                recropped=bool(lm.recropped[i]),
                in_image=None if lm.in_image is None else float(lm.in_image[i]),
                face_params=params,
                skull_coeffs=None if coeffs is None else np.asarray(coeffs[j], np.float32).copy(),
                skull=None if vertices is None else Mesh(vertices[j], self.skull_faces, self.skull_parts,
                                                         self.part_names, self.skull_sd),
                pose=None if params is None else Pose(params["rotation"].copy(), params["translation"].copy(),
                                                      float(params["scale"][0])),
            ))
        return faces

    def predict_person(self, images: "Sequence[ImageInput]", joint: bool = False) -> "PersonResult":
        """One skull from several photos of ONE person (issue #15 item 3; sdk/cranio/person.py).

        The best face of each image is fitted on its own; views whose identity shape is far from the
        others' are rejected, the rest are combined into one shape -> one skull, whose SD (sd_mm) has
        its face-fit part scaled for the number of used views. Every input is listed in
        ``PersonResult.views`` with its pose and whether it was used (and why not). ``joint``: fit one
        shape to all kept views' landmarks in perspective instead (cranio/joint_fit.py), kept only when
        plausible (``PersonResult.combination`` says "joint" or "mean"). Raises
        :class:`cranio.person.NoUsableView` when no image has a face, ImageError for unreadable input.
        """
        from .person import predict_person

        self._need_skull("predict_person")
        if isinstance(images, (str, bytes, os.PathLike, np.ndarray)) or len(images) == 0:
            raise TypeError("predict_person takes a non-empty sequence of images (paths, bytes or RGB arrays)")
        faces, reasons, sizes = [], [], []
        for image in images:
            rgb = load_image(image)
            found = self.predict_rgb(rgb)
            faces.append(found[0] if found else None)
            reasons.append("" if found else "no face found")
            sizes.append((rgb.shape[1], rgb.shape[0]))
        return predict_person(self, faces, reasons, sizes, joint)

    def predict_video(self, path: Union[str, os.PathLike], max_frames: int = 8, joint: bool = False) -> "VideoResult":
        """One skull from a video of ONE person (sdk/cranio/video.py): frames decoded with OpenCV, up to
        ``max_frames`` sharp frames of well-spread pose chosen, then :meth:`predict_person` on their faces
        (``joint`` as there).
        Raises ImageError for a file that is not a readable video, NoUsableView when no frame has a face."""
        from .video import predict_video

        self._need_skull("predict_video")
        return predict_video(self, path, max_frames, joint)

    @property
    def fallback_detector(self) -> Optional[Detector]:
        """The full-range fallback detector (opened on first access), or None when not configured."""
        if self._fallback is None and self._fallback_wanted:
            with self._fallback_lock:  # one session even when several threads need it at once
                if self._fallback is None:
                    self._fallback = self._timed(lambda: Detector(self.bundle, self.options.num_threads,
                                                                  key="detector_full",
                                                                  session_cache=self.session_cache), "detector_full")
        return self._fallback

    def detect(self, graph_image: np.ndarray) -> Detections:
        """Detections on the (prepared) graph image, best first, at most ``max_faces``: the configured
        detector, then the full-range fallback when it found fewer faces than asked (options.fallback)."""
        mf = self.options.max_faces
        det = self.detector.run(graph_image, self.score_threshold)
        if self._fallback_wanted and (mf == 0 or len(det) < mf):  # max_faces 0 = all faces
            det = merge_detections(det, self.fallback_detector.run(graph_image, self.score_threshold))
        return det.first(mf) if mf else det

    def landmarks(self, graph_image: np.ndarray, rois: np.ndarray) -> "_Landmarks":
        """Landmarks for each ROI, re-cropped from the landmarks themselves where the presence is below
        the threshold or the landmarks' eye line is more than RECROP_ROLL_DEGREES off the crop's rotation
        (a detector keypoint error); the re-crop replaces the first result when it is better: a higher
        presence when the first was below the threshold, else a presence still above it (the crop from
        the landmarks is trusted over the detector's, as MediaPipe's tracking does: the landmarker's own
        roll estimate is not monotone in the true error, 36 deg off reads 12.5, the first re-crop 15.8,
        the second 4.9). Up to MAX_RECROPS rounds, each only for faces the previous round improved. The C++ runtime
        (predictor.cc RefineLandmarks) makes the same comparisons on the same graph outputs."""
        r = self.landmarker.run(graph_image, rois)
        lm, pres = r.landmarks.copy(), r.presence.copy()
        recropped = np.zeros(len(pres), bool)
        if not (self.options.recrop and self.landmarker.recrop):
            return _Landmarks(lm, pres, recropped, r.in_image)
        lroi, roll, inside = r.landmark_rois.copy(), r.roll_offset.copy(), r.in_image.copy()
        thr = np.float32(self.presence_threshold)
        tol = np.float32(RECROP_ROLL_DEGREES)
        active = np.arange(len(pres))
        for _ in range(MAX_RECROPS):
            active = active[(pres[active] < thr) | (np.abs(roll[active]) > tol)]
            if len(active) == 0:
                break
            r2 = self.landmarker.run(graph_image, lroi[active])
            low = pres[active] < thr
            better = np.where(low, r2.presence > pres[active], r2.presence >= thr)
            idx = active[better]
            lm[idx], pres[idx], lroi[idx] = r2.landmarks[better], r2.presence[better], r2.landmark_rois[better]
            roll[idx], inside[idx] = r2.roll_offset[better], r2.in_image[better]
            recropped[idx] = True
            active = idx
        return _Landmarks(lm, pres, recropped, inside)

    # -- scan ------------------------------------------------------------------------------------
    def predict_scan(self, mesh_or_path: Union[str, os.PathLike, Mesh, Any], units: Union[str, float] = "mm") -> List[Face]:
        """Skull for a 3D face scan: an .obj/.ply/.stl path, a :class:`Mesh`, or any object with
        ``vertices`` [M, 3] and ``faces`` [F, 3] (e.g. a trimesh), in millimetres, any rigid placement.

        The face model (bundle arrays face_mean, face_shape_basis, ...) is fitted to the surface
        (:func:`cranio.scan_fit.fit_face_to_scan`), then the same skull regressor and decoder as for
        photos run. The returned Face has no box/landmarks and ``pose`` None; its skull is in the scan's
        own frame and units (``skull_frame == "scan"``) so it overlays the scan, and ``face_params``
        holds rotation (axis-angle, head -> scan), translation (scan units) and scale (scan units per
        mm) of that placement. ``units``: the scan's unit, "mm" (default), "cm", "m", "in", a number of
        mm per unit, or "auto" (told apart by the scan's size; inches are never guessed).
        """
        from . import scan_fit
        from .mesh import read_mesh

        self._need_skull("predict_scan")
        if isinstance(mesh_or_path, (str, os.PathLike)):
            mesh = read_mesh(mesh_or_path)
            name = str(mesh_or_path)
        else:
            v = getattr(mesh_or_path, "vertices", None)
            f = getattr(mesh_or_path, "faces", None)
            if v is None:
                raise ScanError(f"scan input of type {type(mesh_or_path).__name__} has no vertices; give a path "
                                "or a mesh with vertices [M, 3] and faces [F, 3]")
            try:
                mesh = Mesh(np.asarray(v), np.asarray(f) if f is not None else np.zeros((0, 3), np.uint32))
            except ValueError as e:
                raise ScanError(f"scan mesh: {e}") from None
            if not np.isfinite(mesh.vertices).all():
                raise ScanError("scan mesh: vertex coordinates contain NaN or inf")
            name = "scan mesh"
        model = self._face_model()
        try:
            fit = scan_fit.fit_face_to_scan(mesh.vertices, mesh.faces if len(mesh.faces) else None, model,
                                            units=units)
        except scan_fit.NoFaceFound as e:
            raise NoFaceInScan(f"{name}: {e}") from None
        except (ValueError, RuntimeError, np.linalg.LinAlgError) as e:
            raise ScanError(f"{name}: face model fit failed: {e}") from None
        shape = np.asarray(fit["shape"], np.float32).reshape(1, -1)
        jaw = np.asarray(fit["jaw"], np.float32).reshape(1, 1)
        coeffs = self.skull_regressor.run(shape, self.options.sex_value)
        head = self.skull_decoder.run(coeffs, jaw, shape)[0].astype(np.float64)
        rot = np.asarray(fit["rotation"], np.float64)
        scale = float(fit["scale"])
        in_scan = (scale * head @ rot.T + np.asarray(fit["translation"], np.float64)).astype(np.float32)
        params = {"shape": shape[0], "expression": np.asarray(fit["expression"], np.float32).reshape(-1),
                  "jaw": jaw[0], "rotation": scan_fit.rotation_vector(rot).astype(np.float32),
                  "translation": np.asarray(fit["translation"], np.float32).reshape(3),
                  "scale": np.array([scale], np.float32)}
        return [Face(box=None, score=None, keypoints=None, landmarks=None, presence=None, face_params=params,
                     skull_coeffs=np.asarray(coeffs[0], np.float32).copy(),
                     skull=Mesh(in_scan, self.skull_faces, self.skull_parts, self.part_names), pose=None,
                     skull_frame="scan",
                     scan_fit={"residual_mm": float(fit["residual_mm"]),
                               "inlier_fraction": float(fit["inlier_fraction"]),
                               "plausible": bool(fit["plausible"]), "mahalanobis": float(fit["mahalanobis"]),
                               "mahalanobis_limit": float(fit["mahalanobis_limit"])})]

    def _need_skull(self, what: str) -> None:
        if self.skull_regressor is None:
            raise OptionsError(f"{what} makes a skull, but this Predictor was created with output_skull=False")

    def _face_model(self, use: str = "scan input") -> Dict[str, np.ndarray]:
        """The bundle's face model (scan fit, joint multi-view fit); ScanError naming ``use`` without it."""
        a = self.bundle.arrays
        need = ("face_mean", "face_shape_basis", "face_expression_basis", "face_jaw_weights", "jaw_hinge")
        missing = [k for k in need if k not in a]
        if missing:
            raise ScanError(f"{self.bundle.source}: {use} needs the face model arrays {missing} in the bundle")
        k_reg = self.skull_regressor.spec.inputs[0].shape[-1]
        if isinstance(k_reg, int) and a["face_shape_basis"].shape[0] != k_reg:
            raise ScanError(f"{self.bundle.source}: face_shape_basis has {a['face_shape_basis'].shape[0]} components "
                            f"but skull_regressor takes {k_reg}")
        model = {"mean": a["face_mean"], "shape_basis": a["face_shape_basis"],
                 "expression_basis": a["face_expression_basis"], "jaw_weights": a["face_jaw_weights"],
                 "jaw_hinge": a["jaw_hinge"]}
        if "face_faces" in a:
            model["faces"] = a["face_faces"]
        return model


class _Landmarks(NamedTuple):
    landmarks: np.ndarray           # [N, 468, 3]
    presence: np.ndarray            # [N]
    recropped: np.ndarray           # [N] bool: the landmarks come from a crop around earlier landmarks
    in_image: Optional[np.ndarray]  # [N] fraction of landmarks inside the image (None: older landmarker)


def _lap(tm: Dict[str, float], name: str, t: float) -> float:
    now = time.perf_counter()
    tm[name] = tm.get(name, 0.0) + (now - t)
    return now
