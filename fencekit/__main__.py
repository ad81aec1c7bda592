from fencekit.cli import main

main()
