from imupipe.cli.entry import main

main()
