# The tlcbench manual: `make docs` builds it (mkdocs build --strict); tests/unit/test_docs.py builds it in `make test`.
site_name: tlcbench manual
site_description: A robustness benchmark harness for robot manipulation policies on LIBERO
docs_dir: docs
site_dir: build/site  # build/ is git-ignored
strict: true  # every warning below fails the build
use_directory_urls: false  # pages stay <name>.html: the built site reads the same from disk as served

theme:
  name: mkdocs  # the built-in theme: no theme package to install

markdown_extensions:
  - toc:
      permalink: true

# A link to a missing page, an anchor missing on its page and a page left out of the nav are all warnings.
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Running and results: running.md
  - LIBERO-plus official variants: liberoplus.md
  - LIBERO-PRO: liberopro.md
  - Perturbations and plugins: perturbations.md
  - Policies and checkpoints: policies.md
  - Serving a policy: serving.md
  - Reproducing the paper: reproduce.md
  - Reports and statistics: reports.md
  - Scale and faults: scale.md
  - Performance: performance.md
  - Gymnasium use: gymnasium.md
  - Fidelity to the field: fidelity.md
  - Architecture: architecture.md
  - Development: development.md
  - Design notes: design-notes.md
  - CLI reference: cli.md
