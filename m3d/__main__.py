from m3d.cli.main import main

if __name__ == "__main__":  # not when a worker process of `m3d batch` starts
    main()
