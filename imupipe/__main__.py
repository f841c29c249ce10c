from imupipe.cli.app import main

main()
