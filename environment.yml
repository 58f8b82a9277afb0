# conda users: `conda env create -f environment.yml && conda activate dsm-lite`.
# The same dependencies as pyproject.toml (tests/test_packaging.py checks that they agree).
name: dsm-lite
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - numpy>=1.26
  - scipy>=1.11
  - trimesh>=4.0
  - matplotlib>=3.8
  - tqdm>=4.66
  - threadpoolctl>=3.1
  - psutil>=5.9
  - jupyterlab>=4.0,<5
  - ipywidgets>=8.0,<9
  - pythreejs=2.4.2
  - voila>=0.5,<0.6
  - pytest>=8
  - nbval>=0.11
  - pyyaml>=6
  - pip:
      - torch==2.13.0
      - libigl>=2.5
      - playwright>=1.40
      - -e .
