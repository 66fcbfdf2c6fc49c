# conda alternative to `make setup` (the Makefile and pyproject.toml are the primary route).
#   conda env create -f environment.yml && conda activate parmslab
# tests/test_packaging.py checks that this lists the same packages as pyproject.toml.
name: parmslab
channels:
  - conda-forge
dependencies:
  - python>=3.11
  - numpy>=1.26
  - scipy>=1.11
  - pytorch>=2.2,<=2.13.0
  - matplotlib>=3.8
  - jupyterlab>=4.0
  - ipywidgets>=8.1
  - pyvista>=0.43
  - trame>=3.5
  - trame-vtk>=2.8
  - trame-vuetify>=2.4
  - trame-pyvista>=0.3
  - anywidget>=0.9
  - pyserial>=3.5
  - h5py>=3.9
  - tqdm>=4.66
  - threadpoolctl>=3.1
  - numba>=0.60
  - pytest>=8
  - pytest-timeout>=2.2
  - nbval>=0.11
  - scikit-fem>=9
  - meshio>=5.3
  - pip
  - pip:
      - open3d>=0.18
      - playwright>=1.45
      - pypardiso>=0.4.6   # the "fast" extra (MKL PARDISO for the FEM)
      - -e .
