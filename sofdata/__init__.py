"""sofdata: optical-flow and skill-token datasets from action-free robot videos.

The public API mirrors the CLI: ``open_store`` / ``create_store`` for the episode
store, ``sofdata.flow.load_estimator`` for flow estimators, and one function per
stage in the stage subpackages.

Rooms, in dependency order (a room imports only rooms below it; ``tests/test_layering.py`` checks
that nothing imports ``cli`` and that no two rooms import each other, directly or round a cycle)::

    cli/        Typer commands: parse options, call one library function, format the result
    pipeline/   declarative pipeline files, the stage runner with its fingerprints, the demo
    bench/      throughput measurements behind `sofdata bench`
    view/       the store viewer: pages rendered from the store, static or served on 127.0.0.1
    export/     Hugging Face datasets and LeRobot v3.0 exports of a store
    eval/       closed-loop evaluation: policies built from runs, the MetaWorld bench, `evaluate()`
    policy/     the skill policy, Flow2Action and BC models and their training
    skills/     the FSQ skill tokenizer: model, segments, training, tokenize stage, report
    flow/       flow estimators, what an estimator name means, the flow stage, flow pictures
    ingest/     the ingest stage: source units -> committed episodes (incremental, on Dask too)
    sources/    the format readers (one module per format) and their registry, FileSource base
    sim/        the simulated MetaWorld environment (used by the metaworld source and eval)
    media/      video writer (mp4 / gif)
    parallel/   the generic Dask runner: maps a stage's per-unit task over units, commits results
    train/      training machinery: the loop, run folders and checkpoints, presets, DDP, stage tail, embodiments
    store/      the Zarr layout, readers and writers, staleness (is_current), status, frames, schemas
    errors.py   the error root SofdataError and its kinds
"""

# Before anything imports torch: pin the CPU kernels training uses, so a run trains the same weights on
# another machine (sofdata/train/kernels.py says what and why; SOFDATA_KERNELS=native opts out).
from sofdata.train.kernels import pin_kernels

pin_kernels()

from sofdata._version import __version__
from sofdata.errors import SofdataError
from sofdata.store import Episode, Store, create_store, open_store

__all__ = ["Episode", "SofdataError", "Store", "__version__", "create_store", "open_store"]
