"""Code the tests share that is not a fixture (importable: ``pythonpath = tests``)."""
