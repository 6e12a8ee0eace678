"""Test helpers shared by the test folders: simulated takes, session factories, fixtures in the
public dataset formats, a Foxglove client. Imported as ``helpers.<module>`` (pytest puts
``tests/`` on ``sys.path``: ``pythonpath`` in ``pyproject.toml``)."""
