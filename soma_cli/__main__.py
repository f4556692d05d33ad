from soma_cli.app import main

main()
