# Two commands on a fresh machine:  make run  |  make test
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= demo-out

.PHONY: run test test-full test-model test-fast lint mypy install pyc demo bench resources clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# Byte-compile the package (the editable install does not, and with PYTHONDONTWRITEBYTECODE
# set, as in CI, every `atlasseg` call would compile our modules again: ~75 ms per start).
# Only changed files are compiled.
pyc: $(STAMP)
	@$(BIN)/python -m compileall -q core app benchmarks __main__.py >/dev/null

# Start the GUI on the bundled atlas and sample patient; with no display, run the headless demo.
run: pyc
	@if [ -n "$$DISPLAY$$WAYLAND_DISPLAY" ]; then \
		$(BIN)/atlasseg-gui --atlas default --patient sample; \
	else \
		echo "No display found: running the headless demo instead (output in $(OUT)/)."; \
		$(MAKE) --no-print-directory demo; \
	fi

demo: pyc
	mkdir -p $(OUT)
	$(BIN)/atlasseg segment default resources/sample_patient.vtp \
		-o $(OUT)/sample_segmented.vtp --report $(OUT)/report.json --stages-dir $(OUT)/stages
	$(BIN)/atlasseg render $(OUT)/sample_segmented.vtp -o $(OUT)/sample_segmented.png
	$(BIN)/atlasseg render $(OUT)/stages -o $(OUT)/stages.png
	@echo "Wrote $(OUT)/sample_segmented.vtp, $(OUT)/sample_segmented.png and $(OUT)/stages.png"

# Whole suite, GUI tests included, under a virtual X server. The summary ends with the
# skipped tests counted by reason (tests that need ../shared/data are marked shared_data).
# PYTHONUTF8: text I/O is UTF-8 whatever the locale (CI may run with LANG unset).
XVFB := PYTHONUTF8=1 xvfb-run -a -s "-screen 0 1600x1000x24"
# Two pytest workers (pytest-xdist) on a 2-core machine, more on more cores; each starts its
# own X server (pytest-xvfb: windows of one never take the focus of the other's). The tests of
# one file stay on one worker (their module fixtures are built once).
PARALLEL := -n auto --dist loadfile
test: pyc
	$(XVFB) $(BIN)/python -m pytest -q $(PARALLEL)
	$(MAKE) --no-print-directory test-model

# The GUI's model (app/model) in a process without Qt: pytest-qt off, PySide6 and pyvistaqt
# blocked by tests/app_model/conftest.py (an error if Qt got loaded first).
test-model: pyc
	PYTHONUTF8=1 ATLASSEG_REQUIRE_NO_QT=1 $(BIN)/python -m pytest -q tests/app_model -p no:pytest-qt

# Everything, the minutes-long case sets marked full included (the verdict's 100 fits).
test-full: pyc
	$(XVFB) $(BIN)/python -m pytest -q $(PARALLEL) -m ""
	$(MAKE) --no-print-directory test-model

# The same without the tests marked slow.
test-fast: pyc
	$(XVFB) $(BIN)/python -m pytest -q $(PARALLEL) -m "not slow"

# ruff (config in pyproject.toml), the format check, the import contracts ([tool.importlinter])
# and mypy on core.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports --no-cache
	$(MAKE) --no-print-directory mypy

# mypy on atlasseg.core (the package is the repo root, so it is checked through a link named
# atlasseg). MYPY_BASELINE is the count of errors when the check was added: the count may only
# go down, and the baseline with it; a change that adds an error fails `make lint`.
MYPY_BASELINE := 56
mypy: $(STAMP)
	@mkdir -p build/mypy && ln -sfn "$(CURDIR)" build/mypy/atlasseg
	@cd build/mypy && ../../$(BIN)/mypy -p atlasseg.core > ../mypy.txt 2>&1; \
	n=$$(grep -c ': error:' ../mypy.txt); \
	echo "mypy: $$n errors in atlasseg.core (baseline $(MYPY_BASELINE))"; \
	if [ $$n -gt $(MYPY_BASELINE) ]; then grep ': error:' ../mypy.txt | tail -20; \
		echo "mypy: more errors than the baseline"; exit 1; fi

bench: pyc
	$(BIN)/python -m benchmarks

resources: $(STAMP)
	$(BIN)/python scripts/build_resources.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache .grimp_cache build dist
