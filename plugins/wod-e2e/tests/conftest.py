"""The contract kit's fixtures (``poutine_label.testing.fixtures``): what a third-party plugin's tests use too."""

from poutine_label.testing.fixtures import runner, scripted_engine, scripted_site, tiny_model_dir  # noqa: F401
