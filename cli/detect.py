"""`kr-detect`: cars in a flight folder or a folder of images, through SAHI sliced inference."""

from __future__ import annotations

import time
from pathlib import Path

import click

from keyregion.detection import write_detections
from keyregion.detection.sliced import detect_images
from keyregion.fileio import atomic_files
from keyregion.flight import image_sources, read_image
from keyregion.plots import draw_detections, save_png

from ._common import detector_options, entry_point, json_option, quiet_option, report


@click.command(help=__doc__)
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Detections JSON to write.")
@click.option("--overlay", type=click.Path(path_type=Path),
              help="PNG of the busiest image with its boxes [default: OUTPUT's name + _overlay.png].")
@detector_options
@quiet_option
@json_option
def detect(input_path, output, overlay, detector, quiet, as_json) -> None:
    images = image_sources(input_path)
    source = detector.build()
    start = time.perf_counter()
    detections = detect_images(source.model, images, source.config, progress=not quiet)
    seconds = time.perf_counter() - start
    busiest = max(images, key=lambda p: len(detections[p.name]))
    overlay = overlay or output.with_name(output.stem + "_overlay.png")
    with atomic_files([output, overlay]) as stage:  # the two replace the old ones together
        write_detections(stage(output), detections)
        save_png(stage(overlay), draw_detections(read_image(busiest), detections[busiest.name]))
    total = sum(len(d) for d in detections.values())
    summary = {"images": len(images), "detections": total, "per_image": round(total / len(images), 2),
               "detector": detector.name, "slicing": detector.slicing.to_json(), "seconds": round(seconds, 2),
               "ms_per_image": round(1000 * seconds / len(images), 1), "output": str(output), "overlay": str(overlay)}
    report(summary, as_json, [f"{total} detections in {len(images)} images ({summary['ms_per_image']} ms each) "
                              f"→ {output}", f"overlay of {busiest.name} → {overlay}"])


main = entry_point(detect, "kr-detect")

if __name__ == "__main__":
    main()
