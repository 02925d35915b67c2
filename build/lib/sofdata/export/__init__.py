"""Sharing datasets: Hugging Face `datasets` export."""
