from m3d.cli.main import main

main()
