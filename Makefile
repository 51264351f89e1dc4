LINT_PATHS = sb3_road/ tests/ benchmarks/ examples/

test:
	python -m pytest -n 2 tests/

lint:
	ruff check $(LINT_PATHS)

format:
	ruff check --fix $(LINT_PATHS)
	black -l 127 $(LINT_PATHS)

type:
	mypy sb3_road/

docs:
	python -m sphinx -W --keep-going -b html docs docs/_build/html

.PHONY: test lint format type docs
