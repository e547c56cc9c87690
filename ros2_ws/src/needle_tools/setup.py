from setuptools import find_packages, setup

package_name = 'needle_tools'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    tests_require=['pytest'],  # colcon test runs pytest (setup.cfg [tool:pytest])
    zip_safe=True,
    maintainer='Needle steering developers',
    maintainer_email='needle-steering@example.org',
    description='Recorder, bag tools, replay, echo, latency, report and the ros2-style verbs.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'needle_bag = needle_tools.bag_cli:main',
            'needle_replay = needle_tools.replay:main',
            'needle_echo = needle_tools.echo:main',
            'needle_latency = needle_tools.latency:main',
            'needle_report = needle_tools.report:main',
            'needle_ros = needle_tools.ros_cli:main',
        ],
    },
)
