"""Measurements behind `sofdata bench ...` (figures are measured, never asserted in tests)."""
