LINT_PATHS = sb3_road/ tests/ benchmarks/

test:
	python -m pytest -n 2 tests/

lint:
	ruff check $(LINT_PATHS)

format:
	ruff check --fix $(LINT_PATHS)
	black -l 127 $(LINT_PATHS)

type:
	mypy sb3_road/

.PHONY: test lint format type
