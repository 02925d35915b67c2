from sofdata.cli.app import main

main()
