"""`python -m bathyslam` entry point."""

from bathyslam.cli import main

main()
