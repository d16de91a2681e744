# Conda environment with the same pins as pyproject.toml (tests/test_project.py checks they agree).
#   conda env create -f environment.yml && conda activate minimotovla && pip install -e . --no-deps
name: minimotovla
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - numpy==2.4.6
      - matplotlib==3.11.2
      - jupyterlab==4.6.7
      - viser==1.1.1
      - mujoco==4.0.1
      - opencv-python-headless==5.1.0.95
      - pytest==9.2.0
      - nbmake==1.5.5
      - tqdm==4.70.1
      - nbformat==5.11.1
      - gymnasium==1.4.0
      - pyarrow==27.0.0
      - ruff==0.17.7
      - hypothesis==6.177.1
