"""Browse a store in a web browser: episodes, frames, flow, skill tokens, actions (``sofdata view``)."""
