# Every target bootstraps itself on a fresh clone.
PY      ?= python3.11
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed-$(shell cat requirements.txt | md5sum | cut -c1-8)

.PHONY: venv test test-blender42 demo bench extension clean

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

# The add-on tests on Blender 4.2 LTS (the manifest's minimum), in a venv of their own.
VENV42  := .venv42
VPY42   := $(VENV42)/bin/python
STAMP42 := $(VENV42)/.installed-$(shell cat requirements.txt | md5sum | cut -c1-8)

$(STAMP42): requirements.txt
	test -x $(VPY42) || $(PY) -m venv $(VENV42)
	$(VPY42) -m pip install -q --upgrade pip
	grep -v '^bpy' requirements.txt > $(VENV42)/requirements42.txt
	$(VPY42) -m pip install -q bpy==4.2.23 -r $(VENV42)/requirements42.txt
	rm -f $(VENV42)/.installed-*
	touch $(STAMP42)

# bpy 4.2 as a module crashes at interpreter exit once a PointerProperty with a poll callback
# was registered (Blender 4.2 itself quits cleanly): leave through os._exit with pytest's code.
test-blender42: $(STAMP42)
	$(VPY42) -c "import os, sys, pytest; rc = pytest.main(['-q', *sys.argv[1:]]); \
	sys.stdout.flush(); sys.stderr.flush(); os._exit(int(rc))" tests/test_addon*.py

demo: venv
	$(VPY) -m pip install -q -r bench/requirements.txt
	$(VPY) -m demo_scenes.run_demo

bench: venv
	$(VPY) -m pip install -q -r bench/requirements.txt
	$(VPY) bench/surface.py
	$(VPY) bench/domain.py
	$(VPY) bench/overlay.py
	$(VPY) bench/atlas.py
	$(VPY) bench/tetmesh.py
	$(VPY) bench/sculpt.py
	$(VPY) bench/parts.py
	$(VPY) bench/results.py

extension: venv
	$(VPY) addon/build_extension.py

clean:
	rm -rf $(VENV) $(VENV42) dist demo_scenes/out
