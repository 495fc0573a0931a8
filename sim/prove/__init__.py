"""An independent checker of rigorous certificates (``python -m fracjoint.prove.check``)."""
