"""What every command shares: one-line errors with the right exit code, and `--json` output."""

from __future__ import annotations

import functools
import json
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import click

from keyregion import progress
from keyregion.detection import DETECTORS, DetectorSpec, SliceConfig
from keyregion.detection.sliced import MATCH_METRICS, POSTPROCESS_TYPES
from keyregion.errors import InputError
from keyregion.interrupts import STDERR
from keyregion.text import printable

from . import ending_on_signals

json_option = click.option("--json", "as_json", is_flag=True, help="Print one JSON summary object on stdout (last line).")
overwrite_option = click.option("--overwrite", is_flag=True, help="Replace OUT if it exists (atomically, only on success).")
quiet_option = click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
detections_option = click.option(
    "--detections", "detections_path", type=click.Path(path_type=Path),
    help="Use these detections (kr-detect JSON or COCO results, keyed by frame file name) instead of a detector.")
engine_option = click.option(
    "--engine-option", "engine_options", multiple=True, metavar="KEY=VALUE",
    help="A setting of the keypoint engine, repeatable: e.g. features=xfeat (LightGlue on XFeat, the fast one), "
         "resize=0.75, top_k=2048, clahe=true; an unknown key lists the engine's.")
_slices = SliceConfig()


def detector_options(command: Callable) -> Callable:
    """The detector and slicing options of kr-detect, kr-map and kr-locate, handed to the
    command as one `detector: DetectorSpec` (validated here, before any work starts)."""

    @functools.wraps(command)
    def with_spec(*args, detector, model_path, config_path, classes, confidence, slice_size, overlap, standard_pred,
                  postprocess, match_metric, match_threshold, **kwargs):
        slicing = SliceConfig(slice_size=slice_size, overlap=overlap, standard_pred=standard_pred,
                              postprocess=postprocess, match_metric=match_metric, match_threshold=match_threshold,
                              confidence=confidence,
                              classes=tuple(c.strip() for c in classes.split(",") if c.strip()) if classes else None)
        slicing.validate()
        return command(*args, detector=DetectorSpec(detector, model_path, config_path, slicing), **kwargs)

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
        with_spec = option(with_spec)
    return with_spec


def entry_point(command: click.Command, prog: str) -> Callable[[Sequence[str] | None], None]:
    """Wrap a click command: exit 0 ok, 2 bad input (one line, no traceback), 1 failure, 128 + the
    signal when a signal ended it (130 for Ctrl-C; see `ending_on_signals`)."""

    def main(argv: Sequence[str] | None = None) -> None:
        with ending_on_signals(prog), progress.labelled(prog):
            _run(command, prog, argv)

    return main


def _run(command: click.Command, prog: str, argv: Sequence[str] | None) -> None:
    """The command, each way it can end turned into its exit status and at most one line."""
    try:
        code = command.main(args=list(argv) if argv is not None else None, prog_name=prog, standalone_mode=False)
    except click.exceptions.Abort as exc:  # click's word for a KeyboardInterrupt (or EOF at a prompt)
        interrupted = isinstance(exc.__context__, KeyboardInterrupt)
        _say(f"{prog}: {'interrupted' if interrupted else 'aborted'}")
        sys.exit(130 if interrupted else 1)
    except click.ClickException as exc:
        _say(f"{prog}: error: {printable(exc.format_message())} (see {prog} --help)")
        sys.exit(exc.exit_code)
    except InputError as exc:
        _say(f"{prog}: error: {exc}")
        sys.exit(2)
    except KeyboardInterrupt:
        _say(f"{prog}: interrupted")
        sys.exit(130)
    except Exception as exc:  # a failure of ours, not of the input: say so, keep it to one line
        if os.environ.get("KEYREGION_DEBUG"):
            traceback.print_exc()
        _say(f"{prog}: failed: {type(exc).__name__}: {printable(exc)} (set KEYREGION_DEBUG=1 for a traceback)")
        sys.exit(1)
    sys.exit(code if isinstance(code, int) else 0)


def _say(line: str) -> None:
    """A command's last line on stderr, never while a frame decoder has it redirected (`STDERR`)."""
    with STDERR:
        click.echo(line, err=True)


def report(summary: dict, as_json: bool, lines: Sequence[str] = ()) -> None:
    """Human lines to stderr; with --json, the summary as the last line of stdout."""
    for line in lines:
        click.echo(line, err=True)
    for warning in summary.get("warnings", []):
        click.echo(f"warning: {warning}", err=True)
    if as_json:
        click.echo(json.dumps(summary, sort_keys=True))
