"""Band analysis over run results (pure functions of arrays; readers live in ``store``)."""
