# Two commands for people: `make run` and `make test`. Everything else is their plumbing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: run test lint install clean java chromium orthanc bench-peers viewer

$(PY):
	@$(PYTHON) -m venv $(VENV) 2>/dev/null || { \
	  echo "python3 -m venv failed; installing python3-venv (needs root)"; \
	  apt-get update -qq && apt-get install -y -qq python3-venv && $(PYTHON) -m venv $(VENV); }
	@$(PY) -m pip install -q --upgrade pip

$(STAMP): $(PY) pyproject.toml
	@rm -f $(VENV)/.installed-*
	$(PY) -m pip install -q -e '.[test,cad,pi,lint]'
	@touch $@

install: $(STAMP) viewer

run: $(STAMP) viewer
	$(VENV)/bin/retroscope serve

test: lint java chromium orthanc viewer
	$(PY) -m pytest -q

# ruff (pyflakes + pycodestyle) and mypy, as configured in pyproject.toml; before the tests, so a merge that
# brings a new warning stops here
lint: $(STAMP)
	$(PY) -m ruff check src tests
	$(PY) -m mypy

# The gallery's slide viewer, OpenSeadragon, from the npm registry (the range in package.json, the exact version
# in package-lock.json), copied into the package (served as /static/vendor/openseadragon/; in the wheel, so the Pi
# works offline) and never committed. npm comes with apt when missing.
VIEWER := src/retroscope/server/web/vendor/openseadragon
OSD := node_modules/openseadragon/build/openseadragon
viewer: $(VIEWER)/openseadragon.min.js

$(VIEWER)/openseadragon.min.js: package.json package-lock.json
	@command -v npm >/dev/null || { echo "installing npm for the slide viewer (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq npm; }
	npm ci --no-audit --no-fund --ignore-scripts
	@rm -rf $(VIEWER) && mkdir -p $(VIEWER)
	cp -r $(OSD)/openseadragon.min.js $(OSD)/images node_modules/openseadragon/LICENSE.txt $(VIEWER)/

# The OME-TIFF tests open files with Bio-Formats (../shared/tools/bioformats-info), which needs java.
java:
	@command -v java >/dev/null || { echo "installing java for the Bio-Formats tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq default-jre-headless; }

# The browser tests drive Debian's chromium headless (never a browser download).
chromium:
	@command -v chromium >/dev/null || { echo "installing chromium for the browser tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

# Peers of `retroscope bench stitch` whose pins clash with ours, each in its own environment: BaSiCPy 1.2
# (jax CPU wheels; 2.0 pulls torch; its hyperactive must stay on 4.4) and ASHLAR (pyjnius wheel + java).
bench-peers: java $(STAMP)
	$(PY) -m pip install -q -e '.[bench]'  # openflexure-stitching and m2stitch run in our own venv
	@test -x .venv-basicpy/bin/python || $(PYTHON) -m venv .venv-basicpy
	.venv-basicpy/bin/pip install -q 'basicpy>=1.2,<1.3' 'hyperactive>=4.4,<4.5' 'gradient-free-optimizers<1.3' tifffile
	@test -x .venv-ashlar/bin/python || $(PYTHON) -m venv .venv-ashlar
	.venv-ashlar/bin/pip install -q 'ashlar>=1.20,<2' tifffile

clean:
	rm -rf $(VENV) .venv-basicpy .venv-ashlar build src/*.egg-info node_modules $(VIEWER)

# The telepathology tests start a real Orthanc (with its DICOMweb and WSI plugins) on a loopback port, and
# check the DICOM files with dicom3tools' dciodvfy.
orthanc:
	@{ command -v Orthanc >/dev/null && [ -e /usr/share/orthanc/plugins/libOrthancDicomWeb.so ] \
	  && [ -e /usr/share/orthanc/plugins/libOrthancWSI.so ] && command -v dciodvfy >/dev/null; } || { \
	  echo "installing Orthanc, its DICOMweb and WSI plugins and dicom3tools for the PACS tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq orthanc orthanc-dicomweb \
	  orthanc-wsi dicom3tools; }
