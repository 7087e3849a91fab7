# Two commands for people: `make run` and `make test`. Everything else is their plumbing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: run test install clean java chromium orthanc

$(PY):
	@$(PYTHON) -m venv $(VENV) 2>/dev/null || { \
	  echo "python3 -m venv failed; installing python3-venv (needs root)"; \
	  apt-get update -qq && apt-get install -y -qq python3-venv && $(PYTHON) -m venv $(VENV); }
	@$(PY) -m pip install -q --upgrade pip

$(STAMP): $(PY) pyproject.toml
	@rm -f $(VENV)/.installed-*
	$(PY) -m pip install -q -e '.[test,cad,pi]'
	@touch $@

install: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/retroscope serve

test: $(STAMP) java chromium orthanc
	$(PY) -m pytest -q

# The OME-TIFF tests open files with Bio-Formats (../shared/tools/bioformats-info), which needs java.
java:
	@command -v java >/dev/null || { echo "installing java for the Bio-Formats tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq default-jre-headless; }

# The browser tests drive Debian's chromium headless (never a browser download).
chromium:
	@command -v chromium >/dev/null || { echo "installing chromium for the browser tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

clean:
	rm -rf $(VENV) build src/*.egg-info

# The telepathology tests start a real Orthanc (with its DICOMweb and WSI plugins) on a loopback port, and
# check the DICOM files with dicom3tools' dciodvfy.
orthanc:
	@{ command -v Orthanc >/dev/null && [ -e /usr/share/orthanc/plugins/libOrthancDicomWeb.so ] \
	  && [ -e /usr/share/orthanc/plugins/libOrthancWSI.so ] && command -v dciodvfy >/dev/null; } || { \
	  echo "installing Orthanc, its DICOMweb and WSI plugins and dicom3tools for the PACS tests (needs root)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq orthanc orthanc-dicomweb \
	  orthanc-wsi dicom3tools; }
