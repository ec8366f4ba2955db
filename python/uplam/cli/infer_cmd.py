"""``uplam infer``: run a trained checkpoint on images (needs the ``torch`` extra).

Writes, per input image, ``<stem>.npz`` and colourized PNGs (format in
:mod:`uplam.perception.prediction_io`) into ``OUT/<timestamp>/`` plus ``index.json`` that maps
inputs to outputs. torch is imported only when the command runs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from uplam.cli.options import os_error_text, refused

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def expand_images(paths: list[Path]) -> list[Path]:
    """Files as given; folders replaced by their image files (sorted, not recursive)."""
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {p}")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"image not found: {p}")
    return files


def unique_stems(files: list[Path]) -> list[str]:
    """File stems, suffixed ``-1``, ``-2`` where two inputs share one."""
    seen: dict[str, int] = {}
    stems = []
    for f in files:
        n = seen.get(f.stem, 0)
        seen[f.stem] = n + 1
        stems.append(f.stem if n == 0 else f"{f.stem}-{n}")
    return stems


def infer(
    images: Annotated[list[Path], typer.Argument(help="Image files or folders of images.")],
    checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A .safetensors checkpoint.")],
    out: Annotated[Path, typer.Option("--out", help="Results root: OUT/<timestamp>/.")],
    device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 4,
    progress: Annotated[bool, typer.Option("--progress/--no-progress")] = True,
) -> None:
    """Evidence, uncertainty and instances per image, as .npz and colourized PNGs."""
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        typer.echo(
            f"error: uplam infer needs the torch extra ({exc}); pip install 'uplam[torch]'",
            err=True,
        )
        raise typer.Exit(code=2) from None
    from tqdm.auto import tqdm

    from uplam.io import create_run_dir, discard_run_dir
    from uplam.perception.inference import EvidentialSegmenter
    from uplam.perception.mapillary import read_rgb
    from uplam.perception.prediction_io import save_prediction

    try:
        files = expand_images(images)
        segmenter = EvidentialSegmenter.from_checkpoint(checkpoint, device)
        run_dir = create_run_dir(out)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        raise refused(exc) from None
    stems = unique_stems(files)
    index: list[dict[str, Any]] = []
    try:
        for s in tqdm(range(0, len(files), batch_size), desc="infer", disable=not progress):
            chunk = list(range(s, min(s + batch_size, len(files))))
            imgs = [read_rgb(files[i]) for i in chunk]
            raws = segmenter.predict_raw(imgs, batch_size)
            for i, img, raw in zip(chunk, imgs, raws, strict=True):
                written = save_prediction(
                    run_dir, stems[i], raw.perception(), segmenter.taxonomy, raw.logits, img
                )
                index.append({"image": str(files[i]), "outputs": [p.name for p in written]})
    except (FileNotFoundError, ValueError) as exc:
        discard_run_dir(run_dir)
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None
    except OSError as exc:  # a full disk while writing a prediction
        discard_run_dir(run_dir)  # only if it is still empty
        typer.echo(f"error: {os_error_text(exc)} after {len(index)} predictions", err=True)
        raise typer.Exit(code=1) from None
    except KeyboardInterrupt as exc:
        # the predictions written so far stay, listed in index.json
        _write_index(run_dir, checkpoint, segmenter.taxonomy.names, index, interrupted=True)
        note = f"{len(index)} of {len(files)} predictions in {run_dir} (index.json lists them)"
        raise type(exc)(note) from None
    _write_index(run_dir, checkpoint, segmenter.taxonomy.names, index, interrupted=False)
    typer.echo(f"wrote {len(files)} predictions to {run_dir}")


def _write_index(
    run_dir: Path,
    checkpoint: Path,
    classes: tuple[str, ...],
    images: list[dict[str, Any]],
    *,
    interrupted: bool,
) -> None:
    from uplam.io import atomic_write_text

    index: dict[str, Any] = {"checkpoint": str(checkpoint), "classes": list(classes)}
    if interrupted:
        index["interrupted"] = True
    index["images"] = images
    atomic_write_text(run_dir / "index.json", json.dumps(index, indent=2) + "\n")
