"""CompressedImage decoding: Pillow against OpenCV's cv2.imdecode, per image, on rendered demo-scene frames.

    python bench/bench_decode.py [--size 640x480] [--repeats 30] [--quality 90]

Cases: JPEG colour (what image_transport's compressed topic carries), PNG colour, PNG 8-bit grey and PNG 16-bit depth
(millimetres). Both decoders return the same RGB / grey arrays (the table says whether the pixels are identical: JPEG
decoders may round the IDCT differently). Median milliseconds over ``--repeats`` decodes after one warm-up decode;
the faster decoder per format is what ``msg_adapters.images.compressed_to_numpy`` uses.
"""

from __future__ import annotations

import argparse
import io
import time

import numpy as np


def pillow_decode(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        img.load()
        if img.mode in ("L", "I;16", "I;16B", "I;16L", "I"):
            out = np.asarray(img)
            return out.astype(np.uint16) if img.mode != "L" else out.copy()
        return np.asarray(img.convert("RGB")).copy()


def cv2_decode(data: bytes) -> np.ndarray:
    import cv2

    out = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if out.ndim == 3:
        out = cv2.cvtColor(out, cv2.COLOR_BGR2RGB if out.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return out


def median_ms(fn, data: bytes, repeats: int) -> float:
    fn(data)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(data)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="640x480", help="WxH of the rendered frame")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--quality", type=int, default=90, help="JPEG quality (the bag writer's default is 90)")
    args = p.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))

    import cv2

    from msg_adapters.images import numpy_to_compressed_dict
    from opennerf_core.scene import SceneConfig, generate_frames

    frame = next(iter(generate_frames(SceneConfig(width=w, height=h, num_frames=1))[0]))
    gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
    depth_mm = np.clip(np.nan_to_num(frame.depth) * 1000.0, 0, 65535).astype(np.uint16)
    cases = [
        ("jpeg", "rgb8", numpy_to_compressed_dict(frame.rgb, "jpeg", quality=args.quality)["data"]),
        ("png", "rgb8", numpy_to_compressed_dict(frame.rgb, "png")["data"]),
        ("png", "mono8", numpy_to_compressed_dict(gray, "png")["data"]),
        ("png", "16UC1", numpy_to_compressed_dict(depth_mm, "png")["data"]),
    ]
    print(f"== decode one {w}x{h} image, median of {args.repeats} (ms); OpenCV {cv2.__version__}, "
          f"cv2 threads {cv2.getNumThreads()}")
    print(f"{'format':<7}{'pixels':<8}{'kB':>7}{'Pillow':>9}{'cv2':>9}{'speed-up':>10}  same pixels")
    for fmt, kind, data in cases:
        a, b = pillow_decode(data), cv2_decode(data)
        same = a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
        diff = "" if same or a.shape != b.shape else f" (max |diff| {np.abs(a.astype(int) - b.astype(int)).max()})"
        t_pil, t_cv = median_ms(pillow_decode, data, args.repeats), median_ms(cv2_decode, data, args.repeats)
        print(f"{fmt:<7}{kind:<8}{len(data) / 1e3:>7.1f}{t_pil:>9.2f}{t_cv:>9.2f}{t_pil / t_cv:>9.2f}x  "
              f"{'yes' if same else 'no'}{diff}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
