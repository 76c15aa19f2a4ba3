"""`kr-detect`: cars in a flight folder or a folder of images, through SAHI sliced inference."""

from __future__ import annotations

import time
from pathlib import Path

import click

from keyregion.detection import (DETECTORS, FileDetections, ModelDetections, SliceConfig, make_detection_model,
                                 write_detections)
from keyregion.detection.sliced import MATCH_METRICS, POSTPROCESS_TYPES, detect_images
from keyregion.flight import frame_name, image_sources, read_image
from keyregion.plots import draw_detections, save_png

from ._common import entry_point, json_option, quiet_option, report

_slices = SliceConfig()


def detector_options(command):
    """The detector and slicing options kr-detect shares with kr-map and kr-locate."""
    options = [
        click.option("--detector", type=click.Choice(DETECTORS), default="builtin", show_default=True,
                     help="builtin (CarNet, ships with keyregion) or any SAHI backend (needs its extra)."),
        click.option("--model-path", help="Weights of the detector (builtin: a CarNet state dict)."),
        click.option("--config-path", help="Model config, for backends that need one (mmdet)."),
        click.option("--classes", help="Comma-separated class names to keep, e.g. car,van,truck."),
        click.option("--confidence", default=_slices.confidence, show_default=True, help="Minimum score kept."),
        click.option("--slice-size", default=_slices.slice_size, show_default=True, help="SAHI slice size (px)."),
        click.option("--overlap", default=_slices.overlap, show_default=True, help="SAHI slice overlap ratio."),
        click.option("--standard-pred/--no-standard-pred", default=_slices.standard_pred, show_default=True,
                     help="Also run the detector on the whole frame."),
        click.option("--postprocess", type=click.Choice(POSTPROCESS_TYPES), default=_slices.postprocess,
                     show_default=True),
        click.option("--match-metric", type=click.Choice(MATCH_METRICS), default=_slices.match_metric,
                     show_default=True),
        click.option("--match-threshold", default=_slices.match_threshold, show_default=True),
    ]
    for option in reversed(options):
        command = option(command)
    return command


detections_option = click.option(
    "--detections", type=click.Path(path_type=Path),
    help="Use these detections (kr-detect JSON or COCO results, keyed by frame file name) instead of a detector.")


def detection_source(flight, detector, detections, model_path, config_path, classes, confidence, slice_size,
                     overlap, standard_pred, postprocess, match_metric, match_threshold):
    """The detections of a flight's frames: from --detections FILE, or the chosen detector run per frame."""
    if detections is not None:
        return FileDetections(detections, [frame_name(f) for f in flight.frames])
    config = slice_config(classes, confidence, slice_size, overlap, standard_pred, postprocess, match_metric,
                          match_threshold)
    return ModelDetections(make_detection_model(detector, model_path, config_path, confidence), config, detector)


def slice_config(classes, confidence, slice_size, overlap, standard_pred, postprocess, match_metric,
                 match_threshold) -> SliceConfig:
    config = SliceConfig(slice_size=slice_size, overlap=overlap, standard_pred=standard_pred,
                         postprocess=postprocess, match_metric=match_metric, match_threshold=match_threshold,
                         confidence=confidence,
                         classes=tuple(c.strip() for c in classes.split(",") if c.strip()) if classes else None)
    config.validate()
    return config


@click.command(help=__doc__)
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(path_type=Path), help="Detections JSON to write.")
@click.option("--overlay", type=click.Path(path_type=Path),
              help="PNG of the busiest image with its boxes [default: OUTPUT's name + _overlay.png].")
@detector_options
@quiet_option
@json_option
def detect(input_path, output, overlay, detector, model_path, config_path, classes, confidence, slice_size, overlap,
           standard_pred, postprocess, match_metric, match_threshold, quiet, as_json) -> None:
    config = slice_config(classes, confidence, slice_size, overlap, standard_pred, postprocess, match_metric,
                          match_threshold)
    images = image_sources(input_path)
    model = make_detection_model(detector, model_path, config_path, confidence)
    start = time.perf_counter()
    detections = detect_images(model, images, config, progress=not quiet)
    seconds = time.perf_counter() - start
    write_detections(output, detections)
    busiest = max(images, key=lambda p: len(detections[p.name]))
    overlay = overlay or output.with_name(output.stem + "_overlay.png")
    save_png(overlay, draw_detections(read_image(busiest), detections[busiest.name]))
    total = sum(len(d) for d in detections.values())
    summary = {"images": len(images), "detections": total, "per_image": round(total / len(images), 2),
               "detector": detector, "slicing": config.to_json(), "seconds": round(seconds, 2),
               "ms_per_image": round(1000 * seconds / len(images), 1), "output": str(output), "overlay": str(overlay)}
    report(summary, as_json, [f"{total} detections in {len(images)} images ({summary['ms_per_image']} ms each) "
                              f"→ {output}", f"overlay of {busiest.name} → {overlay}"])


main = entry_point(detect, "kr-detect")

if __name__ == "__main__":
    main()
