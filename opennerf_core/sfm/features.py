"""The first two COLMAP stages over one database: images on disk, SIFT features (with cameras), matches.

Shared by :func:`run_sfm` and :func:`triangulate_with_poses`. Images given as arrays are written as PNG (lossless)
into ``workdir/images``; images given as paths are linked there under their own names, so the model's image names
are the user's files.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from opennerf_core.geometry import scale_intrinsics
from opennerf_core.sfm.conventions import K_to_colmap_params
from opennerf_core.sfm.errors import SfmError
from opennerf_core.sfm.options import SfmOptions

ImageInput = np.ndarray | str | Path
"""An [H, W, 3] uint8 RGB array or the path of an image file."""


@dataclass
class PreparedImages:
    """Images laid out for COLMAP: a folder, one name per input image (input order) and each one's size."""

    image_dir: Path
    names: list[str]
    sizes: list[tuple[int, int]]
    """(width, height) per image, as written for COLMAP (upsampled by ``scale``)."""
    scale: int = 1
    """Factor the images were upsampled by (:meth:`SfmOptions.upscale_factor`); :func:`to_input_pixels` takes a
    model back to the input images' pixels."""
    timings: dict[str, float] = field(default_factory=dict)
    """stage -> seconds (extraction, matching)."""


def _quiet_colmap() -> None:
    import pycolmap

    # COLMAP logs every image and pair through glog; the stages report through progress bars instead.
    pycolmap.logging.minloglevel = int(os.environ.get("OPENNERF_COLMAP_LOGLEVEL", "2"))


def _image_size(image: ImageInput) -> tuple[int, int]:
    if isinstance(image, np.ndarray):
        return int(image.shape[1]), int(image.shape[0])
    from PIL import Image

    with Image.open(image) as im:
        return im.size


def prepare_images(images: Sequence[ImageInput], workdir: Path, names: Sequence[str] | None = None,
                   options: SfmOptions | None = None) -> PreparedImages:
    """Write (arrays) or link (paths) every image into ``workdir/images``; names are unique, in input order. Small
    images are written upsampled (``options.upscale_factor`` of the largest one, bicubic; paths are then read and
    written too, a JPEG at quality 98)."""
    import cv2
    from PIL import Image

    if len(images) == 0:
        raise SfmError("no images given")
    image_dir = workdir / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    given = [_image_size(image) for image in images]
    scale = (options or SfmOptions()).upscale_factor(max(max(s) for s in given))
    out_names, sizes = [], []
    for i, image in enumerate(images):
        if isinstance(image, np.ndarray):
            if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
                raise SfmError(f"image {i}: expected [H, W, 3] uint8 RGB, got {image.shape} {image.dtype}")
            name = names[i] if names else f"frame_{i:06d}.png"
        else:
            src = Path(image).resolve()
            if not src.is_file():
                raise SfmError(f"image {i}: {image} is not a file")
            name = names[i] if names else f"{i:06d}_{src.name}"
        target = image_dir / name
        if target.is_symlink() or target.exists():
            target.unlink()
        if scale > 1 or isinstance(image, np.ndarray):
            rgb = image if isinstance(image, np.ndarray) else np.asarray(Image.open(src).convert("RGB"))
            if scale > 1:
                rgb = cv2.resize(rgb, (rgb.shape[1] * scale, rgb.shape[0] * scale), interpolation=cv2.INTER_CUBIC)
            Image.fromarray(rgb).save(target, **({"quality": 98} if target.suffix.lower() in (".jpg", ".jpeg")
                                                 else {}))
        else:
            target.symlink_to(src)
        out_names.append(name)
        sizes.append((given[i][0] * scale, given[i][1] * scale))
    if len(set(out_names)) != len(out_names):
        raise SfmError("image names must be unique")
    return PreparedImages(image_dir=image_dir, names=out_names, sizes=sizes, scale=scale)


def to_input_pixels(reconstruction, scale: int) -> None:
    """A model of images upsampled by ``scale`` -> the same model in the input images' pixels (cameras rescaled,
    keypoints divided; COLMAP's pixel coordinates start at the image corner, so this is a plain division), in
    place; the points' reprojection errors are recomputed."""
    if scale == 1:
        return
    for camera_id in list(reconstruction.cameras):
        camera = reconstruction.cameras[camera_id]
        camera.rescale(camera.width // scale, camera.height // scale)
        reconstruction.cameras[camera_id] = camera
    for image in reconstruction.images.values():
        for point in image.points2D:
            point.xy = point.xy / scale
    reconstruction.update_point_3d_errors()


def extract_features(
    prepared: PreparedImages,
    database_path: Path,
    cameras: np.ndarray | Sequence[np.ndarray] | None,
    options: SfmOptions,
    progress: bool = True,
) -> None:
    """SIFT features of every image into a new database, with cameras: the given intrinsics (fixed; one shared
    camera when all are equal, else one per image) or one shared ``options.camera_model`` camera that the mapper
    refines (COLMAP's initial focal length, 1.2 x the larger image side)."""
    import pycolmap
    from tqdm.auto import tqdm

    _quiet_colmap()
    n = len(prepared.names)
    Ks = _per_image_K(cameras, n)
    if Ks is not None:
        Ks = [scale_intrinsics(K, prepared.scale, prepared.scale) for K in Ks]  # the images COLMAP reads
    sizes_differ = len(set(prepared.sizes)) > 1  # images of different sizes never share a camera
    shared = Ks is None or (not sizes_differ and all(np.allclose(K, Ks[0]) for K in Ks))
    if Ks is None and sizes_differ:
        raise SfmError(f"images have different sizes {sorted(set(prepared.sizes))}; without intrinsics all images "
                       "must have one size (one shared camera)")
    model = "PINHOLE" if Ks is not None else options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.sfm_max_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.domain_size_pooling = options.sift_dsp
    t0 = time.monotonic()
    bar = tqdm(total=n, desc="SfM 1/3 features (SIFT)", unit="image", disable=not progress, dynamic_ncols=True)
    camera_id = -1
    for start in range(0, n, options.extraction_chunk):
        chunk = prepared.names[start:start + options.extraction_chunk]
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = model
        if Ks is not None and shared:
            reader.camera_params = ",".join(f"{v:.10g}" for v in K_to_colmap_params(Ks[0], model))
        if shared and camera_id > 0:
            reader.existing_camera_id = camera_id
        pycolmap.extract_features(
            database_path, prepared.image_dir, image_names=chunk,
            camera_mode=pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu,
        )
        if shared and camera_id < 0:
            with pycolmap.Database.open(database_path) as db:
                camera_id = db.read_all_cameras()[0].camera_id
        bar.update(len(chunk))
    bar.close()
    with pycolmap.Database.open(database_path) as db:
        by_name = {im.name: im for im in db.read_all_images()}
        missing = [name for name in prepared.names if name not in by_name]
        if missing:
            raise SfmError(f"COLMAP could not read {len(missing)} images: {', '.join(missing[:5])}")
        if Ks is not None:
            # Known intrinsics: every camera gets its image's K and a trusted focal length.
            for name, K in zip(prepared.names, Ks, strict=True):
                camera = db.read_camera(by_name[name].camera_id)
                camera.params = K_to_colmap_params(K, model)
                camera.has_prior_focal_length = True
                db.update_camera(camera)
    prepared.timings["extraction"] = time.monotonic() - t0


def _per_image_K(cameras, n: int) -> list[np.ndarray] | None:
    if cameras is None:
        return None
    arr = np.asarray(cameras, dtype=np.float64)
    if arr.shape == (3, 3):
        return [arr] * n
    if arr.shape == (n, 3, 3):
        return list(arr)
    raise SfmError(f"intrinsics: expected one K [3, 3] or one per image [{n}, 3, 3], got shape {arr.shape}")


def match_features(prepared: PreparedImages, database_path: Path, options: SfmOptions, workdir: Path,
                   progress: bool = True) -> str:
    """Match every pair (up to ``exhaustive_max_images`` images) or sequentially with loop detection; returns the
    method used ("exhaustive" or "sequential[+loops]")."""
    import pycolmap
    from tqdm.auto import tqdm

    _quiet_colmap()
    n = len(prepared.names)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.max_error = options.error_threshold_px(max(max(s) for s in prepared.sizes))
    t0 = time.monotonic()
    if options.matching == "exhaustive" or (options.matching == "auto" and n <= options.exhaustive_max_images):
        method, pairs = "exhaustive", n * (n - 1) // 2
    else:
        method = "sequential"
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.quadratic_overlap = options.quadratic_overlap
        pairing.num_threads = options.num_threads
        if options.loop_detection and n > 3 * options.sequential_overlap:  # shorter: the overlap covers it
            pairing.loop_detection = True
            pairing.loop_detection_period = options.loop_detection_period
            if not options.vocab_tree_path:
                with tqdm(total=1, desc="SfM 2/3 matching: vocabulary tree for loop detection", unit="tree",
                          disable=not progress, dynamic_ncols=True) as bar:
                    pairing.vocab_tree_path = str(build_vocab_tree(database_path, workdir))
                    bar.update(1)
            else:
                pairing.vocab_tree_path = options.vocab_tree_path
            method += "+loops"
        pairs = n * options.sequential_overlap
    with tqdm(total=pairs, desc=f"SfM 2/3 matching ({method}, image pairs)", unit="pair", disable=not progress,
              dynamic_ncols=True) as bar, _matched_pairs_into(bar, database_path, enabled=progress):
        if method == "exhaustive":
            pycolmap.match_exhaustive(database_path, matching_options=matching, verification_options=verification,
                                      device=pycolmap.Device.cpu)
        else:
            pycolmap.match_sequential(database_path, matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=pycolmap.Device.cpu)
    prepared.timings["matching"] = time.monotonic() - t0
    return method


@contextlib.contextmanager
def _matched_pairs_into(bar, database_path: Path, enabled: bool = True, period_s: float = 0.5):
    """While COLMAP's matcher runs, count the image pairs it has written to the database (a read-only connection
    beside its writer; the database is in WAL mode) into the progress ``bar``; at the end the bar holds the final
    count. A count that cannot be read (locked, not yet created) is skipped."""
    import sqlite3
    import threading

    stop = threading.Event()

    def count() -> int | None:
        try:
            with contextlib.closing(sqlite3.connect(f"file:{database_path}?mode=ro", uri=True, timeout=0.1)) as db:
                return int(db.execute("SELECT COUNT(*) FROM matches").fetchone()[0])
        except sqlite3.Error:
            return None

    def show(value: int | None) -> None:
        if value is not None and value != bar.n:
            bar.total = max(bar.total or 0, value)
            bar.n = value
            bar.refresh()

    def poll() -> None:
        while not stop.wait(period_s):
            show(count())

    thread = threading.Thread(target=poll, name="sfm-matching-progress", daemon=True) if enabled else None
    if thread is not None:
        thread.start()
    try:
        yield
    finally:
        stop.set()
        if thread is not None:
            thread.join()
            final = count()
            if final is not None:
                bar.total = final
                show(final)


def build_vocab_tree(database_path: Path, workdir: Path, max_descriptors: int = 50_000) -> Path:
    """A vocabulary tree trained on this database's own SIFT descriptors (COLMAP's vocab_tree_builder), for loop
    detection when no pre-trained tree is given (none can be downloaded here). Its k-means is the cost: at most
    ``max_descriptors`` descriptors (a random sample), ~50 per visual word up to 1024 words, 10 iterations. Loop
    detection only has to rank a sequence's own images (measured: 97k descriptors into 1939 words, 20 iterations,
    took a minute on 2 cores for 72 images)."""
    import pycolmap

    with pycolmap.Database.open(database_path) as db:
        descs = [np.asarray(db.read_descriptors(im.image_id).data) for im in db.read_all_images()]
    data = np.concatenate([d for d in descs if len(d)], axis=0)
    if len(data) > max_descriptors:
        data = data[np.random.default_rng(0).choice(len(data), max_descriptors, replace=False)]
    index = pycolmap.VisualIndex.create(128, 64)  # SIFT descriptors [128], Hamming embedding [64]
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = int(min(1024, max(256, len(data) // 50)))
    build.num_iterations = 10
    with _stdout_to_devnull():  # faiss's k-means prints sample-size warnings on the C stdout
        index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT,
                                                            data.astype(np.float32)))
    path = workdir / "vocab_tree.bin"
    index.write(path)
    return path


@contextlib.contextmanager
def _stdout_to_devnull():
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
