"""The ingest stage: source units read by the readers in ``sofdata.sources`` and committed to a store."""

from sofdata.ingest.stage import IngestOptions, IngestReport, UnitResult, ingest

__all__ = ["IngestOptions", "IngestReport", "UnitResult", "ingest"]
