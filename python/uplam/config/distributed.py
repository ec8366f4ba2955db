"""Fleet-scale map building on Dask (``uplam.distributed``): partitioning, merging, the store."""

from __future__ import annotations

from pydantic import Field

from uplam.config.base import ConfigModel


class DistributedConfig(ConfigModel):
    """How a multi-drive build is cut into tasks and how its tile store is written.

    None of these change the cells of the map (the fixed-point sums merge exactly); only
    ``chunk_frames`` can change landmark ids where tracking across a chunk boundary is
    ambiguous (see docs/scaling.md).
    """

    chunk_frames: int = Field(
        200, ge=1, description="frames per partition (one task builds one partial map)"
    )
    block_tiles: int = Field(
        8, ge=1, le=64, description="tiles per block edge; one merge/write task per block"
    )
    merge_fan_in: int = Field(4, ge=2, le=64, description="pieces merged per reduction task")
    retries: int = Field(2, ge=0, description="re-runs of a task that raised an exception")
    compression_level: int = Field(5, ge=0, le=9, description="Blosc/zstd level of the store")
    skip_bad_drives: bool = Field(
        False,
        description="leave out a drive that cannot be read (malformed or truncated files, "
        "I/O errors) instead of failing the build; the map is that of the other drives",
    )
