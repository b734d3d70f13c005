# Every target bootstraps itself on a fresh clone.
PY      ?= python3.11
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed-$(shell cat requirements.txt | md5sum | cut -c1-8)

.PHONY: venv test demo bench extension clean

venv: $(STAMP)

$(STAMP): requirements.txt
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# bpy pins numpy 1.26.x; keep it there (numpy<2 in requirements.txt).
	$(VPY) -m pip install -q -r requirements.txt
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

test: venv
	$(VPY) -m pytest -q tests

demo: venv
	$(VPY) -m pip install -q -r bench/requirements.txt
	$(VPY) -m demo_scenes.run_demo

bench: venv
	$(VPY) -m pip install -q -r bench/requirements.txt
	$(VPY) bench/surface.py
	$(VPY) bench/domain.py
	$(VPY) bench/overlay.py
	$(VPY) bench/atlas.py
	$(VPY) bench/results.py

extension: venv
	$(VPY) addon/build_extension.py

clean:
	rm -rf $(VENV) dist demo_scenes/out
