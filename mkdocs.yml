# The documentation site: `make docs` builds it into site/; tests/test_docs.py builds it with --strict.
site_name: ClearField
site_description: Autonomous robotic suction of flowing blood, in simulation and under a surgeon's supervision.
docs_dir: docs
site_dir: site
strict: true

theme:
  name: readthedocs
  highlightjs: false  # a built-in theme with nothing fetched from the network

nav:
  - Overview: index.md
  - Command line: cli.md
  - REST API and live channel: api.md
  - The method: algorithm.md
  - Results: results.md
  - The simulator: simulator.md
  - A da Vinci over ROS: ros.md
  - Safety: safety.md
  - Architecture: architecture.md
  - Development: development.md

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code

# Under strict, each of these warnings fails the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
