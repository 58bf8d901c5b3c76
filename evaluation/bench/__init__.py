"""``marloc bench``: run a configuration over a scene's query sequences and score it."""
