from labelfactory.cli import main

main()
