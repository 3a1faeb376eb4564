# The documentation site: `mkdocs build --strict` (CI, .ci/run) or `mkdocs serve`.
# Reference pages are generated at build time from the code's data (docs/hooks.py calls
# edopt.cli.docs); numbers in hand-written pages are {{ ... }} placeholders filled from
# committed data (docs/README.md).
site_name: edopt
site_description: Design and verify distributed cluster economic dispatch schemes for VPP-aggregated microgrids
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  /hooks.py
  /README.md
hooks:
  - docs/hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            heading_level: 3
validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - Why the paper's Case 2 fails: tutorials/case2.md
      - Design your own problem from networkx graphs: tutorials/networkx.md
      - Explore weight objectives: tutorials/objectives.md
      - A scenario sweep: tutorials/sweep.md
  - How-to guides:
      - Verify and write reports: how-to/reports.md
      - Generator limits and coupled constraints: how-to/limits.md
      - Margins and real communication: how-to/communication.md
      - Link failures: how-to/link-failures.md
      - Run the scheme as agents across hosts: how-to/agents.md
      - Sweeps on a Dask cluster: how-to/dask.md
      - Standard test systems: how-to/ieee.md
      - Run the self-test campaign: how-to/selftest.md
      - Faults: how-to/faults.md
      - A day of operation: how-to/day.md
      - Subgrids joining and leaving: how-to/plug.md
  - Reference:
      - Command line: reference/cli.md
      - Check codes: reference/checks.md
      - Problem-file schema: reference/problem-file.md
      - Sweep-spec schema: reference/sweep-spec.md
      - Output files and fields: reference/outputs.md
      - Exit codes: reference/exit-codes.md
      - Error codes: reference/errors.md
      - Python API: reference/api.md
      - Benchmark run: reference/benchmarks.md
  - Explanation:
      - The model and the scheme: explanation/model.md
      - Weight design: explanation/weights.md
      - Perron vectors: explanation/perron.md
      - Weight routes: explanation/weight-routes.md
      - Weights for the network (co-design): explanation/codesign.md
      - Packet loss and the estimator: explanation/loss.md
      - Where the paper is silent: explanation/choices.md
      - The paper's claims, verdict by verdict: explanation/claims.md
      - Readings of the paper: explanation/paper-readings.md
      - Limits of the scheme: explanation/limits.md
      - Benchmarks: explanation/benchmarks.md
      - Performance: explanation/performance.md
  - Release notes: changelog.md
